//! The fleet report every vehicle service gives: each vehicle's report,
//! their counters summed (derived, never re-listed), and what the fleet
//! host saw (joins, leaves, takeovers).

use auvtwin_controller::ControllerVehicleReport;
use auvtwin_identifier::IdentifierVehicleReport;
use auvtwin_node::{driver::Outcome, Service};
use auvtwin_wire::Stats;
use serde::{Deserialize, Serialize};

/// What a vehicle's report gives its fleet's.
pub trait VehicleReport {
    type Stats: Stats + Default;
    fn vehicle(&self) -> &str;
    fn stats(&self) -> &Self::Stats;
    /// Payloads refused, and of those, the ones naming another vehicle.
    fn rejected(&self) -> (u64, u64);
}

/// A vehicle a standby took over.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Takeover {
    pub vehicle: String,
    /// Seconds since the service started.
    pub at_s: f64,
}

/// A fleet's report: totals of every vehicle's counters, and each report.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(bound(
    serialize = "R: Serialize, R::Stats: Serialize",
    deserialize = "R: Deserialize<'de>, R::Stats: Deserialize<'de>"
))]
pub struct FleetReport<R: VehicleReport> {
    pub vehicles: usize,
    #[serde(flatten)]
    pub totals: R::Stats,
    pub rejected: u64,
    pub misrouted: u64,
    /// Vehicles that joined / left while it ran ('*').
    pub joined: u64,
    pub left: u64,
    /// Vehicles taken over from another instance (standby).
    pub takeovers: Vec<Takeover>,
    pub per_vehicle: Vec<R>,
}

impl<R: VehicleReport> FleetReport<R> {
    /// The totals of `per_vehicle`.
    pub fn of(per_vehicle: Vec<R>) -> Self {
        let mut totals = R::Stats::default();
        let (mut rejected, mut misrouted) = (0, 0);
        for r in &per_vehicle {
            totals.merge(r.stats());
            let (n, m) = r.rejected();
            rejected += n;
            misrouted += m;
        }
        FleetReport {
            vehicles: per_vehicle.len(),
            totals,
            rejected,
            misrouted,
            joined: 0,
            left: 0,
            takeovers: Vec::new(),
            per_vehicle,
        }
    }

    /// The totals of `per_vehicle`, with what the driver's host saw.
    pub fn of_run<S: Service>(per_vehicle: Vec<R>, outcome: &Outcome<S>) -> Self {
        FleetReport {
            joined: outcome.joined,
            left: outcome.left,
            takeovers: (outcome.takeovers.iter())
                .map(|(vehicle, at_s)| Takeover {
                    vehicle: vehicle.clone(),
                    at_s: *at_s,
                })
                .collect(),
            ..FleetReport::of(per_vehicle)
        }
    }

    pub fn vehicle(&self, v: &str) -> Option<&R> {
        self.per_vehicle.iter().find(|r| r.vehicle() == v)
    }

    /// The vehicles taken over.
    pub fn taken_over(&self) -> impl Iterator<Item = &str> {
        self.takeovers.iter().map(|t| t.vehicle.as_str())
    }
}

/// Each core's report is a vehicle report of its stats.
macro_rules! vehicle_report {
    ($($report:ty => $stats:ty),* $(,)?) => {$(
        impl VehicleReport for $report {
            type Stats = $stats;
            fn vehicle(&self) -> &str {
                &self.vehicle
            }
            fn stats(&self) -> &Self::Stats {
                &self.stats
            }
            fn rejected(&self) -> (u64, u64) {
                (self.rejected, self.misrouted)
            }
        }
    )*};
}

vehicle_report! {
    ControllerVehicleReport => auvtwin_controller::ControllerStats,
    IdentifierVehicleReport => auvtwin_identifier::IdentifierStats,
}
