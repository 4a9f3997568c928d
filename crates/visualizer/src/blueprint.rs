//! The layouts the viewer opens on. One vehicle: speed tracking on top,
//! command and rate below, model and events beside. A fleet: the overview
//! (every vehicle's tracking error on one plot, each vehicle's model
//! version) beside the detail of one vehicle.

use rerun::blueprint::components::{PanelState, PlayState};
use rerun::blueprint::{
    Blueprint, BlueprintPanel, ContainerLike, Horizontal, SelectionPanel, TextLogView, TimePanel,
    TimeSeriesView, Vertical,
};

use crate::logger::{fleet_path, path};

/// The detail views of one vehicle.
fn detail(vehicle: &str) -> ContainerLike {
    let ts = |name: &str, item: &str| {
        TimeSeriesView::new(name).with_contents([format!("+ /{}/**", path(vehicle, item))])
    };
    let left = Vertical::new([
        ts(
            &format!("{vehicle}: speed, reference, model prediction"),
            "speed",
        )
        .into(),
        ts(&format!("{vehicle}: propeller s and its bounds"), "command").into(),
        ts(&format!("{vehicle}: Δs per step and its bounds"), "rate").into(),
    ])
    .with_row_shares([2.0, 1.0, 1.0]);
    let right = Vertical::new([
        TimeSeriesView::new(format!("{vehicle}: model one-step prediction error (m/s)"))
            .with_contents([format!("+ /{}", path(vehicle, "model/error"))])
            .into(),
        ts(&format!("{vehicle}: MPC solve time"), "mpc").into(),
        TextLogView::new(format!("{vehicle}: model versions and plant events"))
            .with_contents([format!("+ /{}", path(vehicle, "log"))])
            .into(),
    ]);
    Horizontal::new([left.into(), right.into()])
        .with_column_shares([2.0, 1.0])
        .into()
}

/// The layout: one vehicle's detail, or with `fleet` the fleet overview
/// beside the detail of `focus`.
pub fn blueprint(focus: &str, fleet: bool) -> Blueprint {
    let root: ContainerLike = if fleet {
        let overview = Vertical::new([
            TimeSeriesView::new("fleet: tracking error v − r (m/s), every vehicle")
                .with_contents([format!("+ /{}/**", fleet_path("tracking_error"))])
                .into(),
            TimeSeriesView::new("fleet: model version of each vehicle")
                .with_contents([format!("+ /{}/**", fleet_path("model_version"))])
                .into(),
        ])
        .with_row_shares([2.0, 1.0]);
        Horizontal::new([overview.into(), detail(focus)])
            .with_column_shares([1.0, 2.0])
            .into()
    } else {
        detail(focus)
    };
    Blueprint::new(root)
        .with_auto_views(false)
        .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
        .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
        // On the twin's clock, following the newest data: the plots show the whole run.
        .with_time_panel(
            TimePanel::new()
                .with_timeline("sim_time")
                .with_play_state(PlayState::Following)
                .with_state(PanelState::Collapsed),
        )
}
