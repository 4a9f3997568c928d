//! The benchmarks of `auvtwin bench` (and the criterion benches in
//! `benches/`): figures that need a running loop, many MPC steps, a fleet
//! of processes or a big bag. They read the services' reports as the
//! services' own types, so a renamed field fails to parse instead of
//! reading 0. A harness, like a binary: its errors are `anyhow`.
//!
//! - [`loops`]: the control loop over Zenoh, one process and three.
//! - [`mpc`]: the MPC's step, the optimiser alone, against clarabel, the
//!   exact reference and (feature `osqp`) OSQP.
//! - [`visualizer`]: the demo's cost of plotting.
//! - [`fleet`]: a fleet of vehicles on one machine, with the host's stalls.
//! - [`partitions`]: a fleet split in partitions, on one router, a mesh on
//!   loopback, or a mesh of network-namespace hosts ([`netns`]).
//! - [`flood`]: a controller's memory under a flood of bad and foreign puts.
//! - [`ros2`]: ROS 2 vehicles (stand-ins in process) through one bridge.
//! - [`bag`]: `fit` on a synthetic bag.
//! - [`host`]: what the host did while a bench ran.

pub mod bag;
pub mod drift;
pub mod fleet;
pub mod flood;
pub mod host;
pub mod loops;
pub mod mpc;
pub mod netns;
pub mod partitions;
pub mod ros2;
pub mod visualizer;

pub use bag::{bag, BagFigures};
pub use drift::{drift_cost, DriftCost};
pub use fleet::{fleet, fleet_baseline, FleetBench, FleetFigures};
pub use flood::{flood, FloodFigures};
pub use loops::{loop_in_process, loop_processes, LoopFigures};
pub use mpc::{mpc_bench, mpc_loop, HorizonFigures, MpcBench};
pub use partitions::{partitions, PartitionBench, PartitionFigures, Routers};
pub use ros2::{ros2, Ros2Bench, Ros2Figures};
pub use visualizer::{visualizer_cost, VisualizerCost};

use anyhow::{Context, Result};
use auvtwin_koopman::KoopmanModel;
use auvtwin_sim::identify::{self, FitOptions, NoProgress};
use auvtwin_sim::MissionSettings;
use auvtwin_twin::{PlantConfig, Preset};

/// The paper's model: its identification experiment on `plant`.
pub fn paper_model(plant: &PlantConfig) -> Result<KoopmanModel> {
    Ok(identify::fit(&FitOptions::paper(plant.clone()), &mut NoProgress)?.model)
}

/// The paper's mission: its plant, 60 s, its reference repeated every 8 s,
/// one vehicle.
pub fn paper_mission() -> MissionSettings {
    MissionSettings {
        plant: PlantConfig::preset(Preset::Paper),
        duration_s: 60.0,
        reference: auvtwin_domain::Reference {
            period: Some(8.0),
            ..auvtwin_domain::Reference::paper()
        },
        preview: false,
        vehicles: vec!["auv1".into()],
        spread: 0.0,
        ident: Default::default(),
        dither: 0.0,
        mpc: Default::default(),
        excitation_seed: 8,
        run_id: "bench".into(),
    }
}

/// A report one of the services printed, as its own type.
pub fn parse<T: serde::de::DeserializeOwned>(bytes: &[u8], what: &str) -> Result<T> {
    serde_json::from_slice(bytes).with_context(|| format!("{what}: not the report it should be"))
}

/// A child process, interrupted and waited for when dropped (a bench that
/// fails leaves nothing running).
#[derive(Debug)]
pub struct Guard(Option<std::process::Child>);

impl Guard {
    pub fn new(child: std::process::Child) -> Self {
        Guard(Some(child))
    }

    pub fn id(&self) -> u32 {
        self.0.as_ref().map_or(0, |c| c.id())
    }

    /// Sends SIGINT (a service's normal stop).
    pub fn interrupt(&mut self) {
        if let Some(c) = &self.0 {
            let _ = std::process::Command::new("kill")
                .args(["-INT", &c.id().to_string()])
                .status();
        }
    }

    /// Waits for the exit and takes the output.
    pub fn wait_with_output(mut self) -> std::io::Result<std::process::Output> {
        self.0.take().expect("a child").wait_with_output()
    }
}

impl Drop for Guard {
    /// A child still running gets 5 s to stop after its interrupt, then
    /// is killed.
    fn drop(&mut self) {
        let Some(mut c) = self.0.take() else { return };
        let until = std::time::Instant::now() + std::time::Duration::from_secs(5);
        while let Ok(None) = c.try_wait() {
            if std::time::Instant::now() >= until {
                let _ = c.kill();
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(10));
        }
        let _ = c.wait();
    }
}
