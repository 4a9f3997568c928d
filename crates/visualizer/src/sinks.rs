//! Where the recording goes: a spawned viewer, a running viewer, a file, or several.

use std::path::PathBuf;

#[cfg(feature = "rerun")]
use crate::service::VisualizerError;

#[cfg(feature = "rerun")]
fn sink_error<E: std::error::Error + Send + Sync + 'static>(
    what: impl Into<String>,
) -> impl FnOnce(E) -> VisualizerError {
    let what = what.into();
    move |e| VisualizerError::Sink {
        what,
        source: Box::new(e),
    }
}

/// The sinks of a recording; any combination.
#[derive(Debug, Clone, Default)]
pub struct Sinks {
    /// Start a viewer (`rerun` on the PATH: `pip install rerun-sdk==0.36.3`).
    pub spawn: bool,
    /// Stream to a running viewer, e.g. `rerun+http://127.0.0.1:9876/proxy`.
    pub connect: Option<String>,
    /// Save an `.rrd` recording.
    pub save: Option<PathBuf>,
}

impl Sinks {
    /// Whether nothing would receive the recording.
    pub fn is_empty(&self) -> bool {
        !self.spawn && self.connect.is_none() && self.save.is_none()
    }

    /// A recording stream writing to every sink.
    #[cfg(feature = "rerun")]
    pub fn open(
        &self,
        application: &'static str,
        layout: Option<crate::blueprint::Layout>,
    ) -> Result<rerun::RecordingStream, VisualizerError> {
        use rerun::sink::LogSink;
        let mut sinks: Vec<Box<dyn LogSink>> = Vec::new();
        if let Some(path) = &self.save {
            let f = rerun::sink::FileSink::new(path.clone()).map_err(sink_error(format!(
                "creating the recording {}",
                path.display()
            )))?;
            sinks.push(Box::new(f));
        }
        let mut url = self.connect.clone();
        if self.spawn {
            let opts = rerun::SpawnOptions::default();
            rerun::spawn(&opts).map_err(sink_error(
                "spawning the rerun viewer (is `rerun` on the PATH? pip install rerun-sdk==0.36.3)",
            ))?;
            url.get_or_insert_with(|| format!("rerun+http://127.0.0.1:{}/proxy", opts.port));
        }
        if let Some(u) = &url {
            let uri: rerun::external::re_uri::ProxyUri = u.parse().map_err(sink_error(format!(
                "viewer URL {u:?} (expected rerun+http://HOST:PORT/proxy)"
            )))?;
            sinks.push(Box::new(rerun::sink::GrpcSink::new(uri)));
        }
        let rec = rerun::RecordingStreamBuilder::new(application)
            .set_sinks(sinks)
            .map_err(sink_error("opening the rerun recording"))?;
        if let Some(l) = layout {
            l.send(&rec, true)
                .map_err(sink_error("sending the layout"))?;
        }
        Ok(rec)
    }

    /// Whether a viewer watches live (then the plots follow the newest
    /// 30 s; a saved file alone opens on the whole run).
    pub fn is_live(&self) -> bool {
        self.spawn || self.connect.is_some()
    }
}

impl std::fmt::Display for Sinks {
    /// The sinks as their flags: `--spawn-viewer --connect-viewer URL --rrd-out FILE`.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut parts = Vec::new();
        if self.spawn {
            parts.push("--spawn-viewer".to_string());
        }
        if let Some(u) = &self.connect {
            parts.push(format!("--connect-viewer {u}"));
        }
        if let Some(p) = &self.save {
            parts.push(format!("--rrd-out {}", p.display()));
        }
        match parts.is_empty() {
            true => f.write_str("no sink"),
            false => f.write_str(&parts.join(" ")),
        }
    }
}
