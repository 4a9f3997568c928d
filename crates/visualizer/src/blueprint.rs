//! The layout the viewer opens on: speed tracking on top, command and rate
//! below, model and events beside.

use rerun::blueprint::components::{PanelState, PlayState};
use rerun::blueprint::{
    Blueprint, BlueprintPanel, Horizontal, SelectionPanel, TextLogView, TimePanel, TimeSeriesView,
    Vertical,
};

use crate::logger::path;

/// The blueprint for one vehicle.
pub fn blueprint(vehicle: &str) -> Blueprint {
    let ts = |name: &str, item: &str| {
        TimeSeriesView::new(name).with_contents([format!("+ /{}/**", path(vehicle, item))])
    };
    let left = Vertical::new([
        ts("speed: actual, reference, model prediction", "speed").into(),
        ts("propeller s and its bounds", "command").into(),
        ts("Δs per step and its bounds", "rate").into(),
    ])
    .with_row_shares([2.0, 1.0, 1.0]);
    let right = Vertical::new([
        TimeSeriesView::new("model: one-step prediction error (m/s)")
            .with_contents([format!("+ /{}", path(vehicle, "model/error"))])
            .into(),
        ts("MPC solve time", "mpc").into(),
        TextLogView::new("model versions and plant events")
            .with_contents([format!("+ /{}", path(vehicle, "log"))])
            .into(),
    ]);
    Blueprint::new(Horizontal::new([left.into(), right.into()]).with_column_shares([2.0, 1.0]))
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
