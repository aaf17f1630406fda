//! The command line the launcher gives a stage binary.

use anyhow::{anyhow, bail, Result};
use std::path::PathBuf;

/// What the launcher passes to every stage process.
#[derive(Debug, Clone, PartialEq)]
pub struct StageArgs {
    pub config: PathBuf,
    pub stage: String,
    pub run_id: String,
    /// 0 for the first start, n for the n-th restart (its recording goes to a file of its own).
    pub attempt: u32,
    /// Only validate the stage's section and exit.
    pub check_config: bool,
    /// Also stream the recording to this Rerun viewer / server (a `rerun+http://` URL).
    pub viewer: Option<String>,
}

impl StageArgs {
    pub const USAGE: &'static str =
        "usage: STAGE --config FILE --stage NAME [--run-id ID] [--attempt N] [--viewer URL] [--check-config]\n       STAGE --describe   (its ports and their message types, JSON)";

    pub fn parse(args: impl IntoIterator<Item = String>) -> Result<Self> {
        let mut config = None;
        let mut stage = None;
        let mut run_id = None;
        let mut attempt = 0;
        let mut check_config = false;
        let mut viewer = None;
        let mut args = args.into_iter();
        while let Some(arg) = args.next() {
            let mut value = |name: &str| args.next().ok_or_else(|| anyhow!("{name} needs a value"));
            match arg.as_str() {
                "--config" => config = Some(PathBuf::from(value("--config")?)),
                "--stage" => stage = Some(value("--stage")?),
                "--run-id" => run_id = Some(value("--run-id")?),
                "--attempt" => {
                    attempt = value("--attempt")?
                        .parse()
                        .map_err(|e| anyhow!("--attempt: {e}"))?
                }
                "--check-config" => check_config = true,
                "--viewer" => viewer = Some(value("--viewer")?),
                other => bail!("unknown argument `{other}`\n{}", Self::USAGE),
            }
        }
        Ok(Self {
            config: config.ok_or_else(|| anyhow!("--config is required\n{}", Self::USAGE))?,
            stage: stage.ok_or_else(|| anyhow!("--stage is required\n{}", Self::USAGE))?,
            run_id: run_id.unwrap_or_else(crate::new_run_id),
            attempt,
            check_config,
            viewer,
        })
    }
}
