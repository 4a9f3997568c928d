//! rosbag2's sqlite3 storage: `topics` (id, name, type,
//! serialization_format), `messages` (topic_id, timestamp, data) and, from
//! Iron on, `message_definitions` (topic_type, encoding,
//! encoded_message_definition). Only those columns are read, so every
//! schema version rosbag2 wrote (Foxy to Jazzy) reads the same.

use std::collections::HashMap;
use std::path::Path;

use rusqlite::{Connection, OpenFlags};

use crate::bag::{BagError, Channel, Gather};

/// Reads the wanted topics of one `.db3` file into `g`, each topic's
/// messages in timestamp order.
pub(crate) fn read(file: &Path, g: &mut Gather<'_>) -> Result<(), BagError> {
    let name = file.display().to_string();
    let err = |source| BagError::Sqlite {
        file: name.clone(),
        source,
    };
    if !file.exists() {
        return Err(BagError::Io {
            file: name,
            source: std::io::Error::from(std::io::ErrorKind::NotFound),
        });
    }
    let db = Connection::open_with_flags(file, OpenFlags::SQLITE_OPEN_READ_ONLY).map_err(err)?;
    let definitions = definitions(&db).map_err(err)?;
    let mut topics = db
        .prepare("SELECT id, name, type, serialization_format FROM topics ORDER BY id")
        .map_err(err)?;
    let topics: Vec<(i64, Channel)> = topics
        .query_map([], |r| {
            let ty: String = r.get(2)?;
            Ok((
                r.get(0)?,
                Channel {
                    topic: r.get(1)?,
                    schema: definitions.get(&ty).cloned(),
                    ty,
                    message_encoding: r.get(3)?,
                },
            ))
        })
        .map_err(err)?
        .collect::<Result<_, _>>()
        .map_err(err)?;
    let mut messages = db
        .prepare("SELECT timestamp, data FROM messages WHERE topic_id = ?1 ORDER BY timestamp, id")
        .map_err(err)?;
    for (id, ch) in &topics {
        let readers = g.readers(&name, ch)?;
        if readers.is_empty() {
            continue;
        }
        let mut rows = messages.query([id]).map_err(err)?;
        let mut index = 0;
        while let Some(row) = rows.next().map_err(err)? {
            index += 1;
            let log_time: i64 = row.get(0).map_err(err)?;
            let data = row.get_ref(1).map_err(err)?;
            let data = data.as_blob().map_err(|e| err(e.into()))?;
            g.take(
                &name,
                &ch.topic,
                &readers,
                (index, log_time.max(0) as u64),
                data,
            )?;
        }
    }
    Ok(())
}

/// The definitions a file carries, by type (none before Iron).
fn definitions(db: &Connection) -> rusqlite::Result<HashMap<String, (String, String)>> {
    let has: bool = db.query_row(
        "SELECT count(*) > 0 FROM sqlite_master WHERE type = 'table' AND name = 'message_definitions'",
        [],
        |r| r.get(0),
    )?;
    if !has {
        return Ok(HashMap::new());
    }
    let mut q = db.prepare(
        "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions",
    )?;
    let rows = q.query_map([], |r| Ok((r.get(0)?, (r.get(1)?, r.get(2)?))))?;
    rows.collect()
}
