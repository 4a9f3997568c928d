//! The CSV log format: round trip and every kind of bad input.

use auvtwin_koopman::{check_usable, read_csv, write_csv, Episode};

fn read(text: &str) -> Result<Vec<Episode>, String> {
    read_csv(text.as_bytes(), "log.csv").map_err(|e| e.to_string())
}

#[test]
fn round_trips_exactly_and_keeps_episodes_apart() {
    let eps = vec![
        Episode {
            id: "0".into(),
            t: vec![0.0, 0.01, 0.02],
            v: vec![0.1, 0.123456789012345, -0.3],
            s: vec![1.0, -2.5, 0.0],
        },
        Episode {
            id: "1".into(),
            t: vec![0.0, 0.01],
            v: vec![0.7, 0.71],
            s: vec![3.0, 3.0],
        },
    ];
    let mut buf = Vec::new();
    write_csv(&eps, &mut buf).unwrap();
    let back = read_csv(buf.as_slice(), "mem").unwrap();
    assert_eq!(back, eps);
    // 2 + 1 samples: no pair crosses the episode boundary.
    assert_eq!(back.iter().map(Episode::samples).sum::<usize>(), 3);
}

#[test]
fn columns_in_any_order_with_extras() {
    let eps = read("s,v,extra,t,episode\n1,0.5,x,0,a\n2,0.6,y,0.1,a\n").unwrap();
    assert_eq!(eps[0].v, vec![0.5, 0.6]);
    assert_eq!(eps[0].s, vec![1.0, 2.0]);
}

#[test]
fn missing_column_is_named() {
    let e = read("episode,t,v\n0,0,1\n").unwrap_err();
    assert!(e.contains("missing column `s`"), "{e}");
}

#[test]
fn non_number_names_line_and_value() {
    let e = read("episode,t,v,s\n0,0,1,2\n0,0.01,fast,2\n").unwrap_err();
    assert!(
        e.contains("log.csv:3") && e.contains("\"fast\"") && e.contains("`v`"),
        "{e}"
    );
}

#[test]
fn nan_and_inf_are_rejected_with_line() {
    let e = read("episode,t,v,s\n0,0,1,2\n0,0.01,1,NaN\n").unwrap_err();
    assert!(
        e.contains("log.csv:3") && e.contains("NaN") && e.contains("`s`"),
        "{e}"
    );
    let e = read("episode,t,v,s\n0,0,inf,2\n").unwrap_err();
    assert!(e.contains("log.csv:2") && e.contains("inf"), "{e}");
}

#[test]
fn time_going_backwards_names_line_and_times() {
    let e = read("episode,t,v,s\n0,0,1,2\n0,0.02,1,2\n0,0.01,1,2\n").unwrap_err();
    assert!(
        e.contains("log.csv:4") && e.contains("0.01") && e.contains("0.02"),
        "{e}"
    );
    // Equal times are not progress either.
    assert!(read("episode,t,v,s\n0,0,1,2\n0,0,1,2\n").is_err());
    // A new episode may restart its clock.
    assert!(read("episode,t,v,s\n0,0,1,2\n0,1,1,2\n1,0,1,2\n").is_ok());
}

#[test]
fn interleaved_episodes_are_kept_apart_and_each_must_run_forward() {
    // A fleet's log: rows of two vehicles interleave; each row joins its own
    // episode, so `a`'s two rows pair with each other, never with `b`'s.
    let eps = read("episode,t,v,s\na,0,1,2\nb,0,3,4\na,1,5,6\nb,1,7,8\n").unwrap();
    assert_eq!(eps.len(), 2);
    assert_eq!((eps[0].id.as_str(), &eps[0].v[..]), ("a", &[1.0, 5.0][..]));
    assert_eq!((eps[1].id.as_str(), &eps[1].v[..]), ("b", &[3.0, 7.0][..]));
    // An episode that comes back with earlier times (two logs concatenated)
    // is refused, naming the line and the episode.
    let e = read("episode,t,v,s\na,0,1,2\na,1,1,2\nb,0,1,2\na,0.5,1,2\n").unwrap_err();
    assert!(e.contains("log.csv:5") && e.contains("\"a\""), "{e}");
}

#[test]
fn too_few_usable_rows() {
    let eps = read("episode,t,v,s\n0,0,1,2\n0,1,1,2\n1,0,1,2\n1,1,1,2\n").unwrap();
    let e = check_usable(&eps, 5, "log.csv").unwrap_err().to_string();
    assert!(
        e.contains("only 2 usable samples") && e.contains("5"),
        "{e}"
    );
}

#[test]
fn ragged_rows_are_rejected() {
    let e = read("episode,t,v,s\n0,0,1\n").unwrap_err();
    assert!(e.contains("log.csv"), "{e}");
}

#[test]
fn a_cut_last_line_is_dropped_and_named_and_any_other_short_line_is_an_error() {
    use auvtwin_koopman::read_csv_log;
    let whole = "episode,vehicle,t,v,s,failsafe\na,w,0,0.5,1,false\na,w,0.01,0.6,2,false\n";
    // A writer killed in the middle of the third row: no newline after it.
    let cut = format!("{whole}a,w,0.02,0.");
    let log = read_csv_log(cut.as_bytes(), "twin.csv").unwrap();
    assert_eq!(log.partial_last_line, Some(4));
    assert_eq!(log.episodes[0].v, vec![0.5, 0.6]);
    assert_eq!(
        read_csv_log(whole.as_bytes(), "twin.csv")
            .unwrap()
            .partial_last_line,
        None
    );
    // The same short row ended by its newline is not a cut: an error naming it.
    let e = read(&format!("{whole}a,w,0.02,0.\n")).unwrap_err();
    assert!(e.contains("log.csv") && e.contains("line: 4"), "{e}");
    // Nor is a short row with rows after it, even when the file's last
    // line has no newline.
    let e = read("episode,vehicle,t,v,s,failsafe\na,w,0,0.5\na,w,0.01,0.6,2,false").unwrap_err();
    assert!(e.contains("line: 2"), "{e}");
    // A record with too many fields at the end is an error too.
    let e = read(&format!("{whole}a,w,0.02,0.7,2,false,x")).unwrap_err();
    assert!(e.contains("line: 4"), "{e}");
}
