//! `sgloc`: runs the localisation pipeline and its tools.

mod launcher;

use anyhow::{bail, Context as _, Result};
use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "sgloc", version, about = "Steam-generator inspection robot localisation")]
struct Cli {
    #[command(subcommand)]
    command: Commands,
}

#[derive(Subcommand)]
enum Commands {
    /// Validate the pipeline, start every stage as its own process, supervise them.
    Run {
        /// Pipeline file.
        #[arg(long, default_value = "pipeline.toml")]
        config: PathBuf,
        /// Run id (recording id and iceoryx2 prefix); default: UTC time and pid.
        #[arg(long)]
        run_id: Option<String>,
    },
    /// Open all stage recordings of a run in the Rerun viewer, as one recording.
    View {
        /// A run id under the recordings directory, or a run directory.
        run: String,
        /// Pipeline file whose `run.recordings_dir` holds the run.
        #[arg(long, default_value = "pipeline.toml")]
        config: PathBuf,
    },
}

fn main() -> ExitCode {
    match real_main() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("sgloc: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn real_main() -> Result<ExitCode> {
    match Cli::parse().command {
        Commands::Run { config, run_id } => {
            let end = launcher::run(launcher::RunOptions { config_path: config, run_id })?;
            Ok(match end {
                launcher::RunEnd::Completed => ExitCode::SUCCESS,
                launcher::RunEnd::Interrupted => ExitCode::from(130),
                launcher::RunEnd::Failed(why) => {
                    eprintln!("sgloc: run failed: {why}");
                    ExitCode::FAILURE
                }
            })
        }
        Commands::View { run, config } => view(&run, &config),
    }
}

/// The `.rrd` files of a run, in name order.
pub fn run_recordings(run_dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(run_dir)
        .with_context(|| format!("cannot list {}", run_dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "rrd"))
        .collect();
    files.sort();
    if files.is_empty() {
        bail!("no .rrd files in {}", run_dir.display());
    }
    Ok(files)
}

fn view(run: &str, config: &Path) -> Result<ExitCode> {
    let as_dir = PathBuf::from(run);
    let run_dir = if as_dir.is_dir() {
        as_dir
    } else {
        let recordings = if config.exists() {
            sgloc_runtime::PipelineConfig::load(config)?.recordings_dir()
        } else {
            PathBuf::from("recordings")
        };
        recordings.join(run)
    };
    let files = run_recordings(&run_dir)?;
    // Same application and recording id in every file: the viewer shows them as one recording.
    let status = std::process::Command::new("rerun").args(&files).status();
    match status {
        Ok(s) if s.success() => Ok(ExitCode::SUCCESS),
        Ok(s) => bail!("rerun exited with {s}"),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            bail!("the Rerun viewer is not installed: pip install rerun-sdk==0.36.3")
        }
        Err(e) => Err(e).context("cannot start rerun"),
    }
}
