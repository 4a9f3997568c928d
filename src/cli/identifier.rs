//! `auvtwin identifier`: online identification, alone.

use std::path::PathBuf;

use anyhow::Result;
use auvtwin_identifier::IdentSettings;
use auvtwin_node::{VehicleArgs, ZenohArgs};
use auvtwin_services::controller::DEFAULT_STANDBY_SETTLE;
use auvtwin_services::identifier::IdentifierServiceSettings;
use clap::Args;

use super::args::{load_scenario, EdmdArgs, PlantArgs, PolicyArgs, PRECEDENCE};

#[derive(Args, Debug)]
#[command(after_help = PRECEDENCE)]
pub struct IdentifierArgs {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    #[command(flatten)]
    pub vehicles: VehicleArgs,
    /// Publish for a vehicle only while no active identifier does (the
    /// data is kept warm): after seeing none for --standby-settle at start,
    /// at once when the one serving it leaves.
    #[arg(long)]
    pub standby: bool,
    /// Standby: how long no active identifier must be seen for a vehicle
    /// before a standby started with the fleet serves it (seconds).
    #[arg(long, value_name = "S", default_value_t = DEFAULT_STANDBY_SETTLE.as_secs_f64(), requires = "standby")]
    pub standby_settle: f64,
    /// Take the identification policy from a scenario (name or file).
    #[arg(long)]
    pub scenario: Option<String>,
    #[command(flatten)]
    pub edmd: EdmdArgs,
    #[command(flatten)]
    pub policy: PolicyArgs,
    /// Publish the first model only.
    #[arg(long)]
    pub freeze_after_first: bool,
    /// The vehicles' nominal plant: the health fit publishes drag, thrust
    /// and mass as ratios to it on auv/{v}/health [default: the scenario's
    /// plant; none: no health].
    #[command(flatten)]
    pub plant: PlantArgs,
    /// Mean run length between false drift alarms, in steps [default: 1e11].
    #[arg(long, value_name = "STEPS")]
    pub drift_run_length: Option<f64>,
    /// Steps of the long prediction error the detector watches [default: 10, the MPC's Nh].
    #[arg(long, value_name = "STEPS")]
    pub drift_horizon: Option<usize>,
    /// Steps over which the detector forgets the errors seen in use (its
    /// second scale) [default: 1500; a 10 Hz vehicle: about 300].
    #[arg(long, value_name = "STEPS")]
    pub drift_memory: Option<usize>,
    /// Steps of errors in use before the test runs [default: 500; a 10 Hz
    /// vehicle: about 100].
    #[arg(long, value_name = "STEPS")]
    pub drift_calibration: Option<usize>,
    /// No change detection and no health fit (refits on the schedule only).
    #[arg(long)]
    pub no_drift: bool,
    /// Keep every published model in DIR/{vehicle}/ (one model file each)
    /// and start from the newest.
    #[arg(long, value_name = "DIR")]
    pub history: Option<PathBuf>,
    /// Sign every model payload for its vehicle with this Ed25519 private
    /// key (PKCS#8 PEM, `openssl genpkey -algorithm ed25519`; controllers
    /// check it with --trust-model-key).
    #[arg(long, value_name = "FILE.pem")]
    pub sign_model_key: Option<PathBuf>,
    /// Give every model a life of this many seconds (wall clock): a
    /// controller takes none whose life has ended (`models_expired`), so a
    /// model replayed long after, to a controller with no floor of its own,
    /// is refused. The end is in the signed bytes.
    #[arg(long, value_name = "S", requires = "sign_model_key")]
    pub model_lifetime: Option<u64>,
    /// Print the run's report as JSON on exit.
    #[arg(long)]
    pub json: bool,
}

impl IdentifierArgs {
    /// Defaults, then the scenario's `[identifier]`, then the typed flags.
    pub fn config(&self) -> Result<IdentSettings> {
        Ok(self.settings()?.0)
    }

    /// The policy and the nominal plant of the health fit (a typed plant,
    /// else the scenario's, else none).
    pub fn settings(&self) -> Result<(IdentSettings, Option<auvtwin_domain::Vehicle>)> {
        let sc = load_scenario(self.scenario.as_deref())?;
        let typed = self.plant.preset.is_some() || self.plant.plant.is_some();
        let nominal = match (&sc, typed) {
            (_, true) => Some(self.plant.resolve(None)?.vehicle),
            (Some(sc), false) => Some(sc.plant.vehicle),
            (None, false) => None,
        };
        let mut c = match sc {
            Some(sc) => sc.ident,
            None => IdentSettings::default(),
        };
        self.edmd.apply_ident(&mut c)?;
        self.policy.apply(&mut c);
        c.freeze_after_first |= self.freeze_after_first;
        if let Some(r) = self.drift_run_length {
            c.drift.run_length = r;
        }
        if let Some(h) = self.drift_horizon {
            c.drift.horizon = h;
        }
        if let Some(m) = self.drift_memory {
            c.drift.memory = m;
        }
        if let Some(n) = self.drift_calibration {
            c.drift.calibration = n;
        }
        c.drift.enabled &= !self.no_drift;
        c.validate()?;
        Ok((c, nominal))
    }
}

pub async fn run(a: IdentifierArgs) -> Result<()> {
    let (ident, nominal) = a.settings()?;
    let mut svc = IdentifierServiceSettings::fleet(a.vehicles.resolve()?, ident);
    svc.nominal = nominal;
    if a.standby {
        anyhow::ensure!(
            a.standby_settle.is_finite() && a.standby_settle >= 0.0,
            "--standby-settle must be >= 0 s, got {}",
            a.standby_settle
        );
        svc.standby = Some(std::time::Duration::from_secs_f64(a.standby_settle));
    }
    svc.history = a.history.clone();
    if let Some(s) = a.model_lifetime {
        anyhow::ensure!(s >= 1, "--model-lifetime must be at least 1 s, got {s}");
        svc.model_lifetime = Some(std::time::Duration::from_secs(s));
    }
    if let Some(p) = &a.sign_model_key {
        svc.sign_key = Some(std::sync::Arc::new(
            auvtwin_node::signing::load_signing_key(p)?,
        ));
    }
    let report = auvtwin_node::serve(&a.zenoh, async |session, stop| {
        auvtwin_services::identifier::run(svc, session, stop).await
    })
    .await?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(())
}
