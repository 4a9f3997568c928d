//! `auvtwin controller`: the MPC, alone.

use std::path::PathBuf;

use anyhow::Result;
use auvtwin_controller::ControllerService;
use auvtwin_node::{VehicleArgs, ZenohArgs};
use clap::Args;

use super::args::{load_scenario, HandoverArgs, MpcArgs, PlantArgs, PRECEDENCE};

#[derive(Args, Debug)]
#[command(after_help = PRECEDENCE)]
pub struct ControllerArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    #[command(flatten)]
    pub vehicles: VehicleArgs,
    /// Serve no vehicle while another controller's token for it is alive;
    /// take it over (from the model by query) when that token disappears.
    #[arg(long)]
    pub standby: bool,
    #[command(flatten)]
    pub handover: HandoverArgs,
    /// Take only models signed for the vehicle by this Ed25519 public key
    /// (PEM, `openssl pkey -pubout`; the identifier's --sign-model-key):
    /// unsigned, foreign, re-addressed or altered models are refused and
    /// counted (`signatures_rejected`).
    #[arg(long, value_name = "FILE.pem")]
    pub trust_model_key: Option<std::path::PathBuf>,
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
    pub fn service(&self) -> Result<ControllerService> {
        let sc = load_scenario(self.scenario.as_deref())?;
        let plant = self.plant.resolve(sc.as_ref().map(|s| &s.plant))?;
        let reference = super::args::reference(self.reference.as_deref(), sc.as_ref(), &plant)?;
        let settings = self.mpc.resolve(plant.limits, sc.as_ref())?;
        let mut cfg = ControllerService::fleet(self.vehicles.resolve()?, settings, reference);
        cfg.standby = self.standby;
        if self.handover.handover {
            cfg.command_congestion = zenoh::qos::CongestionControl::Drop;
        }
        cfg.preview = self.mpc.preview;
        cfg.excitation.seed = self.seed;
        cfg.dither = self.mpc.dither(sc.as_ref())?;
        if let Some(p) = &self.model {
            cfg.model = Some(super::load_model(p)?);
        }
        if let Some(p) = &self.trust_model_key {
            cfg.trust_model_key = Some(auvtwin_node::signing::load_verifying_key(p)?);
        }
        Ok(cfg)
    }
}

pub async fn run(a: ControllerArgs) -> Result<()> {
    let cfg = a.service()?;
    let report = auvtwin_node::serve(&a.zenoh, async |session, stop| {
        auvtwin_controller::run(cfg, session, stop).await
    })
    .await?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}
