//! `auvtwin controller`: the MPC, alone.

use std::path::PathBuf;

use anyhow::Result;
use auvtwin_controller::ControllerSettings;
use auvtwin_node::{VehicleArgs, ZenohArgs};
use auvtwin_services::controller::{ControllerServiceSettings, DEFAULT_STANDBY_SETTLE};
use clap::Args;

use super::args::{load_scenario, HandoverArgs, MpcArgs, PlantArgs, PRECEDENCE};

#[derive(Args, Debug)]
#[command(after_help = PRECEDENCE)]
pub struct ControllerArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    #[command(flatten)]
    pub vehicles: VehicleArgs,
    /// Serve a vehicle only while no active controller does: after seeing
    /// none for --standby-settle at start, at once when the one serving it
    /// leaves; yield the moment an active one appears.
    #[arg(long)]
    pub standby: bool,
    /// Standby: how long no active controller must be seen for a vehicle
    /// before a standby started with the fleet serves it (seconds).
    #[arg(long, value_name = "S", default_value_t = DEFAULT_STANDBY_SETTLE.as_secs_f64(), requires = "standby")]
    pub standby_settle: f64,
    #[command(flatten)]
    pub handover: HandoverArgs,
    /// Take only models signed for the vehicle by this Ed25519 public key
    /// (PEM, `openssl pkey -pubout`; the identifier's --sign-model-key):
    /// unsigned, foreign, re-addressed or altered models are refused and
    /// counted (`signatures_rejected`). `VEHICLES=FILE.pem` trusts the key
    /// for those vehicles only (VEHICLES as --vehicles): each identifier's
    /// own key for its own vehicles. May repeat: a set of trusted keys (a
    /// new key rotated in beside the old one, one per identifier).
    #[arg(long, value_name = "[VEHICLES=]FILE.pem")]
    pub trust_model_key: Vec<String>,
    /// Keep each vehicle's highest model version taken in
    /// DIR/{vehicle}.floor (written atomically, fsynced): a restarted
    /// controller takes no model at or below it, so a replayed old signed
    /// model cannot roll the vehicle back. A model whose version cannot be
    /// written is refused and counted (`floor_writes_failed`).
    #[arg(long, value_name = "DIR")]
    pub model_floor: Option<PathBuf>,
    /// Take the plant's limits, the reference, the dither and the correction
    /// gain from a scenario (name or file).
    #[arg(long)]
    pub scenario: Option<String>,
    /// The plant whose limits the MPC keeps.
    #[command(flatten)]
    pub plant: PlantArgs,
    /// Start from this model file instead of asking for the latest (what
    /// `fit --model-out` writes, an identifier's history file, a model
    /// payload or a bare model).
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Reference (file or inline t:v,...) [default: the scenario's, else the
    /// plant's: the paper's, repeated every 8 s].
    #[arg(long)]
    pub reference: Option<String>,
    #[command(flatten)]
    pub mpc: MpcArgs,
    /// Seed of the excitation used before a model exists (and of the dither).
    #[arg(long, default_value_t = 8)]
    pub seed: u64,
    /// Print the run's report as JSON on exit.
    #[arg(long)]
    pub json: bool,
}

impl ControllerArgs {
    /// Defaults, then the scenario, then the typed flags.
    pub fn service(&self) -> Result<ControllerServiceSettings> {
        let sc = load_scenario(self.scenario.as_deref())?;
        let plant = self.plant.resolve(sc.as_ref().map(|s| &s.plant))?;
        let reference = super::args::reference(self.reference.as_deref(), sc.as_ref(), &plant)?;
        let mut core =
            ControllerSettings::new(self.mpc.resolve(plant.limits, sc.as_ref())?, reference);
        core.preview = self.mpc.preview;
        core.excitation.seed = self.seed;
        core.dither = self.mpc.dither(sc.as_ref())?;
        let mut cfg = ControllerServiceSettings::fleet(self.vehicles.resolve()?, core);
        if self.standby {
            anyhow::ensure!(
                self.standby_settle.is_finite() && self.standby_settle >= 0.0,
                "--standby-settle must be >= 0 s, got {}",
                self.standby_settle
            );
            cfg.standby = Some(std::time::Duration::from_secs_f64(self.standby_settle));
        }
        if self.handover.handover {
            cfg.command_congestion = zenoh::qos::CongestionControl::Drop;
        }
        if let Some(p) = &self.model {
            cfg.model = Some(super::load_model(p)?);
        }
        cfg.model_floor = self.model_floor.clone();
        for arg in &self.trust_model_key {
            cfg.trust_model_keys
                .push(auvtwin_node::signing::TrustedKey::parse(arg)?);
        }
        Ok(cfg)
    }
}

pub async fn run(a: ControllerArgs) -> Result<()> {
    let cfg = a.service()?;
    let report = auvtwin_node::serve(&a.zenoh, async |session, stop| {
        auvtwin_services::controller::run(cfg, session, stop).await
    })
    .await?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}
