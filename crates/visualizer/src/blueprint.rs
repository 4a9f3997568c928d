//! The layouts the viewer opens on. One vehicle: speed tracking on top,
//! command and rate below, model and events beside. A fleet: the overview
//! (every vehicle's tracking error on one plot, each vehicle's model
//! version) beside the detail of one vehicle.
//!
//! The time axis of every plot: a finished recording opens on the whole run
//! (the plant change and the recovery on screen without scrolling); a live
//! view follows the newest 30 s. rerun's Rust blueprint builder cannot set a
//! view's axis, so the layout is written here with the blueprint archetypes
//! themselves, as the builder writes them.

use rerun::blueprint::components::{
    AutoViews, ColumnShare, ContainerKind, IncludedContent, PanelState, PlayState, QueryExpression,
    RootContainer, RowShare, ViewClass,
};
use rerun::external::re_log_types::{BlueprintActivationCommand, LogMsg, RecordingId};
use rerun::external::re_sdk_types::blueprint::archetypes::{
    ContainerBlueprint, PanelBlueprint, TimeAxis, TimePanelBlueprint, ViewBlueprint, ViewContents,
    ViewportBlueprint,
};
use rerun::external::re_sdk_types::blueprint::components::TimelineName;
use rerun::external::re_sdk_types::datatypes::{TimeInt, TimeRange, TimeRangeBoundary};
use rerun::{RecordingStream, RecordingStreamBuilder, RecordingStreamResult};

use crate::logger::{fleet_path, path};

/// What the plots' time axis shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TimeWindow {
    /// The whole run (a recording opened after the run).
    WholeRun,
    /// The newest `seconds` before the time cursor, which follows the newest
    /// data (a live view).
    Newest { seconds: u32 },
}

impl TimeWindow {
    /// A live view's window.
    pub const LIVE: TimeWindow = TimeWindow::Newest { seconds: 30 };

    fn range(self) -> TimeRange {
        match self {
            TimeWindow::WholeRun => TimeRange {
                start: TimeRangeBoundary::Infinite,
                end: TimeRangeBoundary::Infinite,
            },
            TimeWindow::Newest { seconds } => TimeRange {
                start: TimeRangeBoundary::CursorRelative(TimeInt(
                    -(seconds as i64) * 1_000_000_000,
                )),
                end: TimeRangeBoundary::CursorRelative(TimeInt(0)),
            },
        }
    }
}

/// A view or a container of the layout.
#[derive(Debug, Clone)]
enum Node {
    View {
        class: &'static str,
        name: String,
        contents: String,
    },
    Split {
        kind: ContainerKind,
        children: Vec<Node>,
        shares: Vec<f32>,
    },
}

fn series(name: String, contents: String) -> Node {
    Node::View {
        class: "TimeSeries",
        name,
        contents,
    }
}

fn split(kind: ContainerKind, children: Vec<Node>, shares: &[f32]) -> Node {
    Node::Split {
        kind,
        children,
        shares: shares.to_vec(),
    }
}

/// The detail views of one vehicle.
fn detail(vehicle: &str) -> Node {
    let all = |item: &str| format!("+ /{}/**", path(vehicle, item));
    let left = split(
        ContainerKind::Vertical,
        vec![
            series(
                format!("{vehicle}: speed, reference, model prediction"),
                all("speed"),
            ),
            series(
                format!("{vehicle}: propeller s and its bounds"),
                all("command"),
            ),
            series(
                format!("{vehicle}: Δs per step and its bounds"),
                all("rate"),
            ),
        ],
        &[2.0, 1.0, 1.0],
    );
    let right = split(
        ContainerKind::Vertical,
        vec![
            series(
                format!("{vehicle}: model one-step prediction error (m/s)"),
                format!("+ /{}", path(vehicle, "model/error")),
            ),
            series(format!("{vehicle}: MPC solve time"), all("mpc")),
            series(
                format!("{vehicle}: drift statistic and its threshold"),
                all("drift"),
            ),
            series(
                format!("{vehicle}: health, drag / thrust / mass to nominal"),
                all("health"),
            ),
            Node::View {
                class: "TextLog",
                name: format!("{vehicle}: model versions and plant events"),
                contents: format!("+ /{}", path(vehicle, "log")),
            },
        ],
        &[],
    );
    split(ContainerKind::Horizontal, vec![left, right], &[2.0, 1.0])
}

/// The layout the viewer opens on.
#[derive(Debug, Clone)]
pub struct Layout {
    root: Node,
    window: TimeWindow,
}

/// The layout: one vehicle's detail, or with `fleet` the fleet overview
/// beside the detail of `focus`; every plot's time axis on `window`.
pub fn blueprint(focus: &str, fleet: bool, window: TimeWindow) -> Layout {
    let root = if fleet {
        let overview = split(
            ContainerKind::Vertical,
            vec![
                series(
                    "fleet: tracking error v − r (m/s), every vehicle".into(),
                    format!("+ /{}/**", fleet_path("tracking_error")),
                ),
                series(
                    "fleet: model version of each vehicle".into(),
                    format!("+ /{}/**", fleet_path("model_version")),
                ),
                series(
                    "fleet: drag ratio of each vehicle (fouled hulls on top)".into(),
                    format!("+ /{}/**", fleet_path("drag_ratio")),
                ),
                Node::View {
                    class: "TextDocument",
                    name: "fleet: vehicles ranked by drag ratio".into(),
                    contents: format!("+ /{}", fleet_path("health_ranking")),
                },
            ],
            &[2.0, 1.0, 1.0, 1.2],
        );
        // The detail's two columns beside the overview, in one row.
        let Node::Split { children, .. } = detail(focus) else {
            unreachable!("the detail is a row of two columns")
        };
        let mut row = vec![overview];
        row.extend(children);
        split(ContainerKind::Horizontal, row, &[1.0, 1.4, 0.7])
    } else {
        detail(focus)
    };
    Layout { root, window }
}

impl Layout {
    /// The views' names, depth first (for tests).
    pub fn view_names(&self) -> Vec<String> {
        fn walk(n: &Node, out: &mut Vec<String>) {
            match n {
                Node::View { name, .. } => out.push(name.clone()),
                Node::Split { children, .. } => children.iter().for_each(|c| walk(c, out)),
            }
        }
        let mut out = Vec::new();
        walk(&self.root, &mut out);
        out
    }

    /// Sends the layout on `rec` as its default and, with `activate`, the
    /// active one at once (a file opened later shows it only when active:
    /// with the default alone the viewer dropped the fleet overview).
    pub fn send(&self, rec: &RecordingStream, activate: bool) -> RecordingStreamResult<()> {
        let application = rec
            .store_info()
            .map(|info| info.application_id().clone())
            .unwrap_or_else(|| "auvtwin".into());
        let msgs = self.messages(application)?;
        let Some(blueprint_id) = msgs.iter().find_map(|m| match m {
            LogMsg::SetStoreInfo(info) => Some(info.info.store_id.clone()),
            _ => None,
        }) else {
            return Ok(());
        };
        rec.send_blueprint(
            msgs,
            BlueprintActivationCommand {
                blueprint_id,
                make_active: activate,
                make_default: true,
            },
        );
        Ok(())
    }

    fn messages(
        &self,
        application: rerun::external::re_log_types::ApplicationId,
    ) -> RecordingStreamResult<Vec<LogMsg>> {
        let (bp, storage) = RecordingStreamBuilder::new(application)
            .recording_id(RecordingId::random())
            .blueprint()
            .memory()?;
        bp.set_time_sequence("blueprint", 0);
        let mut next = 0u128;
        let root = self.log(&bp, &self.root, &mut next)?;
        bp.log(
            "viewport",
            &ViewportBlueprint::new()
                .with_root_container(RootContainer(root.into()))
                .with_auto_views(AutoViews(false.into())),
        )?;
        let collapsed = PanelBlueprint::new().with_state(PanelState::Collapsed);
        bp.log("blueprint_panel", &collapsed)?;
        bp.log("selection_panel", &collapsed)?;
        // On the mission clock (the twin's, continued across its
        // restarts), the cursor following the newest data.
        bp.log(
            "time_panel",
            &TimePanelBlueprint::new()
                .with_state(PanelState::Collapsed)
                .with_timeline(TimelineName(crate::logger::MISSION_TIME.into()))
                .with_play_state(PlayState::Following),
        )?;
        Ok(storage.take())
    }

    /// Logs `node` and its children; returns its id. Ids are numbered in
    /// the order of the walk, so the same layout gives the same blueprint.
    fn log(
        &self,
        bp: &RecordingStream,
        node: &Node,
        next: &mut u128,
    ) -> RecordingStreamResult<uuid::Uuid> {
        *next += 1;
        let id = uuid::Uuid::from_u128(0xa0f7_0000_0000_4000_8000_0000_0000_0000 | *next);
        match node {
            Node::View {
                class,
                name,
                contents,
            } => {
                let at = format!("view/{id}");
                bp.log(
                    format!("{at}/ViewContents"),
                    &ViewContents::new([QueryExpression(contents.clone().into())]),
                )?;
                bp.log(
                    at.clone(),
                    &ViewBlueprint::new(ViewClass((*class).into()))
                        .with_display_name(name.clone())
                        .with_space_origin("/"),
                )?;
                if *class == "TimeSeries" {
                    bp.log(
                        format!("{at}/TimeAxis"),
                        &TimeAxis::new().with_view_range(self.window.range()),
                    )?;
                }
            }
            Node::Split {
                kind,
                children,
                shares,
            } => {
                let mut paths = Vec::with_capacity(children.len());
                for c in children {
                    let child = self.log(bp, c, next)?;
                    paths.push(match c {
                        Node::View { .. } => format!("/view/{child}"),
                        Node::Split { .. } => format!("/container/{child}"),
                    });
                }
                let mut arch = ContainerBlueprint::new(*kind)
                    .with_contents(paths.into_iter().map(|p| IncludedContent(p.into())));
                if !shares.is_empty() {
                    arch = match kind {
                        ContainerKind::Horizontal => {
                            arch.with_col_shares(shares.iter().map(|&s| ColumnShare(s.into())))
                        }
                        _ => arch.with_row_shares(shares.iter().map(|&s| RowShare(s.into()))),
                    };
                }
                bp.log(format!("container/{id}"), &arch)?;
            }
        }
        Ok(id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_finished_run_opens_whole_and_a_live_view_follows_the_newest_30_s() {
        let whole = TimeWindow::WholeRun.range();
        assert_eq!(
            (whole.start, whole.end),
            (TimeRangeBoundary::Infinite, TimeRangeBoundary::Infinite)
        );
        let live = TimeWindow::LIVE.range();
        assert_eq!(
            (live.start, live.end),
            (
                TimeRangeBoundary::CursorRelative(TimeInt(-30_000_000_000)),
                TimeRangeBoundary::CursorRelative(TimeInt(0))
            )
        );
    }

    #[test]
    fn the_fleet_layout_has_the_overview_beside_the_focus_vehicle() {
        let one = blueprint("auv3", false, TimeWindow::WholeRun).view_names();
        assert_eq!(one.len(), 8);
        assert!(one.iter().all(|n| n.starts_with("auv3: ")), "{one:?}");
        let fleet = blueprint("auv3", true, TimeWindow::WholeRun).view_names();
        assert_eq!(fleet.len(), 12);
        assert!(fleet[0].starts_with("fleet: tracking error"), "{fleet:?}");
        assert!(fleet[1].starts_with("fleet: model version"), "{fleet:?}");
        assert!(fleet[2].starts_with("fleet: drag ratio"), "{fleet:?}");
        assert!(fleet[3].starts_with("fleet: vehicles ranked"), "{fleet:?}");
        assert_eq!(fleet[4..], one[..]);
    }

    #[test]
    fn the_layout_is_written_with_a_time_axis_on_every_plot() {
        let layout = blueprint("auv1", true, TimeWindow::WholeRun);
        let msgs = layout.messages("test".into()).unwrap();
        let stores = msgs
            .iter()
            .filter(|m| matches!(m, LogMsg::SetStoreInfo(_)))
            .count();
        assert!(stores >= 1);
        // One chunk per archetype logged: per view its contents and
        // blueprint, per plot its axis (10 of the 12 views are plots), per
        // container one, the viewport and three panels.
        let chunks = msgs
            .iter()
            .filter(|m| matches!(m, LogMsg::ArrowMsg(..)))
            .count();
        assert_eq!(chunks, 12 * 2 + 10 + 4 + 1 + 3, "{chunks}");
    }
}
