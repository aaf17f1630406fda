//! `sgloc`: runs the localisation pipeline and its tools.

mod bench;
mod calibrate;
mod chessboard;
mod clocks;
mod corners;
mod eval;
mod family;
mod harness;
mod install_trial;
mod launcher;
mod lenses;
mod progress;
mod report;
mod serve_rtsp;
mod soak;

use anyhow::{bail, Context as _, Result};
use clap::{Parser, Subcommand};
use std::path::{Path, PathBuf};
use std::process::ExitCode;

#[derive(Parser)]
#[command(
    name = "sgloc",
    version,
    about = "Steam-generator inspection robot localisation"
)]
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
        /// Also stream every stage to a Rerun viewer: one already running at URL
        /// (rerun+http://HOST:PORT/proxy), or a viewer spawned now when no URL is given.
        #[arg(long, num_args = 0..=1, value_name = "URL")]
        viewer: Option<Option<String>>,
        /// No progress line.
        #[arg(long)]
        quiet: bool,
        /// Start nothing: check the pipeline as a run would (every stage's section, the
        /// types on its topics) and print it resolved (an overlay merged into its base).
        #[arg(long)]
        check: bool,
    },
    /// Send the operator's install entry (each claw's tube) to a running pipeline's
    /// extrinsics stage, and print the extrinsics it solves.
    Calibrate {
        /// The run id of the running pipeline.
        run: String,
        /// A claw's tube as the plant writes it (`[site] numbering`), CLAW=TUBE such as
        /// `1=R41C37` or `1="R3C60 HL"` (at least three; CLAW=ROW,COL where the site keeps the
        /// sheet's own numbers); checked against the tubes the sheet sees. Without any: print
        /// the tubes the sheet sees the claws in.
        #[arg(long = "claw", value_name = "CLAW=TUBE")]
        claws: Vec<String>,
        /// With no --claw: install the tubes the sheet sees the claws in.
        #[arg(long, conflicts_with_all = ["claws", "show"])]
        confirm: bool,
        /// Send nothing: print the extrinsics the running pipeline uses now.
        #[arg(long, conflicts_with = "claws")]
        show: bool,
        /// Pipeline file of the run (its `install` topic).
        #[arg(long, default_value = "pipeline.toml")]
        config: PathBuf,
        /// The extrinsics stage's name in that file.
        #[arg(long, default_value = "extrinsics")]
        stage: String,
        /// How long to wait for the extrinsics, seconds.
        #[arg(long, default_value_t = 30.0)]
        timeout: f64,
    },
    /// Zhang calibration from chessboard images (OpenCV), written as an OpenCV camera file.
    CalibrateIntrinsics {
        /// Inner corners, COLSxROWS.
        #[arg(long)]
        chessboard: chessboard::Board,
        /// Square side, in the unit extrinsics should come out in (e.g. metres).
        #[arg(long)]
        square: f64,
        /// Keep fx/fy at 1 (OpenCV's CALIB_FIX_ASPECT_RATIO).
        #[arg(long)]
        fix_aspect_ratio: bool,
        /// The lens model: standard, rational, thin_prism or fisheye. Unset: the one the views
        /// support best, by the reprojection of views held out of the calibration.
        #[arg(long, value_parser = |s: &str| sgloc_geometry::LensModel::parse(s).map_err(|e| e.to_string()))]
        lens: Option<sgloc_geometry::LensModel>,
        /// Output camera file (OpenCV FileStorage YAML).
        #[arg(short, long)]
        output: PathBuf,
        /// Use corners from this JSON file instead of detecting them.
        #[arg(long)]
        corners: Option<PathBuf>,
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// Camera pose (rvec, tvec) of a chessboard in each image, with sgloc's own solver.
    Pose {
        /// Camera file (OpenCV or ROS YAML).
        #[arg(long)]
        camera: PathBuf,
        #[arg(long)]
        chessboard: chessboard::Board,
        #[arg(long)]
        square: f64,
        /// Use corners from this JSON file instead of detecting them.
        #[arg(long)]
        corners: Option<PathBuf>,
        #[arg(required = true)]
        images: Vec<PathBuf>,
    },
    /// Render a simulated crawl session as a dataset: frames, truth, calibration views.
    Sim {
        /// Scenario file (TOML); see scenarios/paper.toml.
        #[arg(long, default_value = "scenarios/paper.toml")]
        scenario: PathBuf,
        /// Output directory (created).
        #[arg(long)]
        out: PathBuf,
        /// Only the truth, the gait events and the scenario: no image rendered.
        #[arg(long)]
        truth_only: bool,
        /// A family of scenes (TOML of ranges): draw `--scenes` scenes from it and write each
        /// as a scenario file (OUT/scenes/) and a dataset (OUT/<scene name>/).
        #[arg(long)]
        family: Option<PathBuf>,
        #[arg(long, default_value_t = 10)]
        scenes: u32,
    },
    /// A simulated IP camera: the scenario's session rendered, encoded as H.264 and served live
    /// from GStreamer's RTSP server at its own frame interval until stopped. The first line
    /// printed is the stream's rtsp:// URL; the world clock (for examples/controller.py
    /// --world-clock) goes to --clock.
    ServeRtsp {
        #[arg(long, default_value = "scenarios/stream.toml")]
        scenario: PathBuf,
        #[arg(long, default_value_t = 8554)]
        port: u16,
        #[arg(long, default_value = "127.0.0.1")]
        address: String,
        /// Frames between two IDR frames (0: two seconds' worth, an IP camera's default).
        #[arg(long, default_value_t = 0)]
        gop: u32,
        #[arg(long, default_value_t = 6000)]
        bitrate_kbps: u32,
        /// Where the world clock is written (epoch of frame 0, frame interval).
        #[arg(long, default_value = "recordings/serve-rtsp.clock.json")]
        clock: PathBuf,
        /// Keep the epoch already in --clock: a camera back from a reboot, mid-session.
        #[arg(long)]
        resume: bool,
    },
    /// The paper's experiment through the real pipeline: Table 2's counterpart for the paper's
    /// method and sgloc's default, without and with the dynamic update, and Fig. 7 as a PNG.
    Eval {
        /// Scenario file (TOML).
        #[arg(long, default_value = "scenarios/paper.toml")]
        scenario: PathBuf,
        /// Runs: the scenario, then the same with the next seeds (each seed renders its session).
        #[arg(long, default_value_t = 1)]
        runs: u32,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Directory for the runs, camera calibrations and the figure.
        #[arg(long, default_value = "recordings/eval")]
        out: PathBuf,
        /// Directory holding pipeline.toml and pipeline.paper.toml (and reference/).
        #[arg(long, default_value = ".")]
        pipelines: PathBuf,
        /// A Python with reference/requirements.txt installed: also run the Python reference of
        /// the paper's method on the same frames (default: $SGLOC_REF_PYTHON if set).
        #[arg(long, env = "SGLOC_REF_PYTHON")]
        python: Option<PathBuf>,
        /// A family of scenes (TOML of ranges, `scenarios/family.toml`): run the campaign over
        /// `--scenes` scenes drawn from it instead of the paper's experiment.
        #[arg(long)]
        family: Option<PathBuf>,
        /// Scenes drawn from the family.
        #[arg(long, default_value_t = 10)]
        scenes: u32,
        /// The first scene's index (to split or resume a campaign).
        #[arg(long, default_value_t = 0)]
        first_scene: u32,
        /// The campaign also runs the paper's method on every scene.
        #[arg(long)]
        paper: bool,
        /// Keep each campaign scene's rendered frames in the render cache (by default they are
        /// removed once the scene has played: a campaign's renders would fill a disk, and a
        /// scene's file renders it again).
        #[arg(long)]
        keep_renders: bool,
        /// The campaign stops (its report kept) before it renders or plays another scene once
        /// the disk of its recordings or of the render cache has less than this free, GB.
        #[arg(long, default_value_t = 2.0)]
        min_free_gb: f64,
    },
    /// Latency, throughput and memory of the real pipeline on this machine: each stage's time,
    /// the iceoryx2 hop, capture to RobotPose, the highest frame rate with none dropped, resident
    /// and shared memory, and proof that frames are not copied between processes.
    Bench {
        /// Frame sizes to measure, WIDTHxHEIGHT, comma-separated.
        #[arg(long, default_value = "2560x1440,1920x1080", value_delimiter = ',')]
        resolutions: Vec<String>,
        /// Frame rates tried, ascending, comma-separated; the ladder stops at the first that drops.
        #[arg(
            long,
            default_value = "5,10,15,20,30,45,60,90,120",
            value_delimiter = ','
        )]
        rates: Vec<f64>,
        /// Length of each trial, seconds (at least one play of the bench session).
        #[arg(long, default_value_t = 8.0)]
        seconds: f64,
        /// The detect stage's mode: tracked (the default pipeline's) or full (every frame whole).
        #[arg(long, default_value = "tracked")]
        detect_mode: String,
        /// The start of each trial, left out of the latencies (its drops are reported apart).
        #[arg(long, default_value_t = 1.0)]
        warmup_seconds: f64,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Directory for the runs, sessions and camera files.
        #[arg(long, default_value = "recordings/bench")]
        out: PathBuf,
        /// Directory holding pipeline.toml (and reference/).
        #[arg(long, default_value = ".")]
        pipelines: PathBuf,
        /// A Python with reference/requirements.txt installed: time the Python reference of the
        /// paper's method on the same frames (default: $SGLOC_REF_PYTHON if set).
        #[arg(long, env = "SGLOC_REF_PYTHON")]
        python: Option<PathBuf>,
        /// The stages' `run.realtime_priority` (SCHED_FIFO 1 to 99, 0 off; default: pipeline.toml's).
        #[arg(long)]
        realtime_priority: Option<u32>,
        /// The runs' `run.cpu_dma_latency_us`: no idle core slower than this to wake (0: idle
        /// cores poll; default: pipeline.toml's).
        #[arg(long)]
        cpu_dma_latency_us: Option<u32>,
        /// Processes spinning on the CPUs beside every trial, in the normal class (a busy
        /// machine: a build, another robot process).
        #[arg(long, default_value_t = 0)]
        busy: u32,
        /// The sheet witness beside the chain in every trial, as a plant runs it (the default
        /// measures the frame path alone).
        #[arg(long)]
        with_sheet: bool,
    },
    /// Run the default pipeline with the simulated controller's clock off the host's by each
    /// offset while the stages are told the clocks agree (then once estimating the offset), and
    /// report the claws in their true tube, wrong and unflagged, flagged, and the errors.
    Clocks {
        /// The controller clock's offsets, ms.
        #[arg(long, value_delimiter = ',', default_value = "0,10,50,200")]
        offsets_ms: Vec<f64>,
        #[arg(long, default_value = "pipeline.toml")]
        config: PathBuf,
        /// Directory for the runs.
        #[arg(long, default_value = "recordings/clocks")]
        out: PathBuf,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Run the pipeline for hours on the bench session played again and again, and report each
    /// stage's memory, open files and latency over time, and the recording's size per hour.
    Soak {
        /// How long, hours.
        #[arg(long, required_unless_present = "report")]
        hours: Option<f64>,
        /// Do not run: report on the soak run in this directory (its vitals and files).
        #[arg(long)]
        report: Option<PathBuf>,
        /// Frames per second.
        #[arg(long, default_value_t = 30.0)]
        rate: f64,
        /// Frame size, WIDTHxHEIGHT.
        #[arg(long, default_value = "2560x1440")]
        resolution: String,
        /// The detect stage's mode.
        #[arg(long, default_value = "tracked")]
        detect_mode: String,
        /// Memory growth is measured from this far into the run.
        #[arg(long, default_value_t = 5.0)]
        warmup_minutes: f64,
        /// Latency is summed up over windows this long.
        #[arg(long, default_value_t = 10.0)]
        window_minutes: f64,
        /// The run's `run.segment_minutes` (default: the pipeline's default).
        #[arg(long)]
        segment_minutes: Option<f64>,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
        /// Directory for the run, the session and the camera file.
        #[arg(long, default_value = "recordings/soak")]
        out: PathBuf,
        /// Directory holding pipeline.toml.
        #[arg(long, default_value = ".")]
        pipelines: PathBuf,
    },
    /// How close detected corners come to the truth: single markers rendered at sizes, rolls
    /// and obliquities drawn at random, detected as the detect stage detects them.
    Corners {
        /// Views rendered.
        #[arg(long, default_value_t = 600)]
        views: usize,
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Marker sides, px (the views cycle through them).
        #[arg(long, default_value = "20,24,32,48,96")]
        sides: String,
        /// The largest angle between a marker's normal and the line of sight, degrees.
        #[arg(long, default_value_t = 60.0)]
        max_obliquity: f64,
        /// Frame size, WIDTHxHEIGHT.
        #[arg(long, default_value = "1920x1080")]
        resolution: String,
        /// The lens's horizontal field of view, degrees.
        #[arg(long, default_value_t = 90.0)]
        hfov: f64,
        /// The lens's first radial distortion coefficient.
        #[arg(long, default_value_t = -0.1, allow_hyphen_values = true)]
        k1: f64,
        /// Fit markers in the image's pixels, without the camera's calibration (the detect
        /// stage without `camera`).
        #[arg(long)]
        no_lens: bool,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// How a family's lenses calibrate: each scene's chessboard views rendered and calibrated
    /// as a campaign calibrates them (the lens model chosen by held-out views), scored against
    /// the true camera over the whole image.
    Lenses {
        /// The family whose scenes' lenses are calibrated.
        #[arg(long, default_value = "scenarios/envelope.toml")]
        family: PathBuf,
        /// The first scene's index.
        #[arg(long, default_value_t = 0)]
        first: u32,
        /// How many scenes' lenses.
        #[arg(long, default_value_t = 24)]
        lenses: u32,
        /// Also write the report as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Try a simulated scene's install as operators would meet it, on its install frame
    /// through the stages' own cores: the install from the sheet alone, the true entry, and
    /// every wrong entry by one tube (the whole pattern a step each way, the other leg, each
    /// claw alone). Prints the answers as JSON (`sgloc eval` adds the same to each scene).
    InstallTrial {
        /// The scene's scenario file.
        scenario: PathBuf,
        /// Pipeline file with a sheet stage (the settings the answers are given with).
        #[arg(long, default_value = "pipeline.toml")]
        config: PathBuf,
    },
    /// The session's report in RUN/report/: the tube-sheet map (PNG), the cycles and the
    /// tubes the probe guides faced (CSV), and one HTML page with the run's figures.
    Report {
        /// A run id under the recordings directory, or a run directory.
        run: String,
        /// Pipeline file whose `run.recordings_dir` holds the run.
        #[arg(long, default_value = "pipeline.toml")]
        config: PathBuf,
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
        Commands::Calibrate {
            run,
            claws,
            confirm,
            show,
            config,
            stage,
            timeout,
        } => {
            let timeout = std::time::Duration::from_secs_f64(timeout);
            if show {
                calibrate::show(&run, &config, &stage, timeout)
            } else {
                let request = match (claws.is_empty(), confirm) {
                    (false, _) => calibrate::Request::Entry(claws),
                    (true, true) => calibrate::Request::FromSheet,
                    (true, false) => calibrate::Request::AskSheet,
                };
                calibrate::run(&run, &request, &config, &stage, timeout)
            }
        }
        Commands::Run {
            check: true,
            config,
            ..
        } => {
            let config = sgloc_runtime::PipelineConfig::load(&config)?;
            // Printed first: a pipeline refused below is shown as its stages would read it.
            print!("{}", launcher::resolved_text(&config));
            launcher::validate(&config)?;
            eprintln!(
                "sgloc: {}: {} stages, checked",
                config.path.display(),
                config.stages.len()
            );
            Ok(ExitCode::SUCCESS)
        }
        Commands::Run {
            config,
            run_id,
            viewer,
            quiet,
            check: false,
        } => {
            let end = launcher::run(launcher::RunOptions {
                config_path: config,
                run_id,
                viewer,
                progress: !quiet,
                report: true,
                stage_log: None,
            })?;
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
        Commands::InstallTrial { scenario, config } => {
            let trial = install_trial::trial(&config, &scenario)?;
            println!("{}", serde_json::to_string_pretty(&trial)?);
            Ok(ExitCode::SUCCESS)
        }
        Commands::Report { run, config } => {
            let written = report::write(&run_dir_of(&run, &config)?)?;
            println!(
                "{} cycles: {}",
                written.cycles,
                written.dir.join("index.html").display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Commands::Clocks {
            offsets_ms,
            config,
            out,
            json,
        } => {
            let report = clocks::run(&clocks::ClocksOptions {
                config,
                offsets_ms,
                out,
            })?;
            print!("{}", clocks::table(&report));
            if let Some(path) = json {
                std::fs::write(&path, serde_json::to_vec_pretty(&report)?)?;
                println!("written: {}", path.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Commands::Soak {
            hours,
            report,
            rate,
            resolution,
            detect_mode,
            warmup_minutes,
            window_minutes,
            segment_minutes,
            json,
            out,
            pipelines,
        } => {
            if let Some(run_dir) = report {
                let report = soak::report(&run_dir, warmup_minutes, window_minutes)?;
                print!("{}", soak::table(&report));
                if let Some(path) = json {
                    std::fs::write(&path, serde_json::to_vec_pretty(&report)?)?;
                    println!("written: {}", path.display());
                }
                return Ok(ExitCode::SUCCESS);
            }
            let options = soak::SoakOptions {
                hours: hours.unwrap_or_default(),
                rate_hz: rate,
                resolution: bench::parse_resolution(&resolution)?,
                detect_mode,
                warmup_minutes,
                window_minutes,
                segment_minutes,
                json: json.clone(),
                out,
                pipelines,
            };
            let report = soak::run(&options)?;
            print!("{}", soak::table(&report));
            if let Some(path) = json {
                println!("written: {}", path.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Commands::Eval {
            family: Some(family),
            scenes,
            first_scene,
            paper,
            keep_renders,
            min_free_gb,
            json,
            out,
            pipelines,
            ..
        } => {
            let out = if out == Path::new("recordings/eval") {
                PathBuf::from("recordings/campaign")
            } else {
                out
            };
            let options = eval::CampaignOptions {
                family,
                scenes,
                first: first_scene,
                paper,
                keep_renders,
                json: json.clone(),
                out,
                pipelines,
                min_free_gb,
            };
            let report = eval::campaign(&options)?;
            print!("{}", eval::campaign_table(&report));
            let failed = report["pooled"]["default"]["wrong_unflagged"]
                .as_u64()
                .unwrap_or(0);
            if let Some(why) = report["stopped"].as_str() {
                eprintln!(
                    "sgloc eval: the campaign stopped part way (its report: {}): {why}",
                    options.out.join("campaign.json").display()
                );
                return Ok(ExitCode::from(2));
            }
            Ok(if failed == 0 {
                ExitCode::SUCCESS
            } else {
                ExitCode::from(1)
            })
        }
        Commands::Eval {
            scenario,
            runs,
            json,
            out,
            pipelines,
            python,
            family: None,
            ..
        } => {
            let report = eval::run(&eval::EvalOptions {
                scenario,
                runs,
                json: json.clone(),
                out,
                pipelines,
                python,
            })?;
            print!("{}", eval::table(&report));
            println!("figure: {}", report["figure"].as_str().unwrap_or(""));
            if let Some(path) = json {
                println!("written: {}", path.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Commands::Bench {
            resolutions,
            rates,
            seconds,
            detect_mode,
            warmup_seconds,
            json,
            out,
            pipelines,
            python,
            realtime_priority,
            cpu_dma_latency_us,
            busy,
            with_sheet,
        } => {
            let resolutions = resolutions
                .iter()
                .map(|r| bench::parse_resolution(r))
                .collect::<Result<Vec<_>>>()?;
            let options = bench::BenchOptions {
                resolutions,
                rates_hz: rates,
                seconds,
                detect_mode,
                warmup_seconds,
                json: json.clone(),
                out,
                pipelines,
                python,
                realtime_priority,
                cpu_dma_latency_us,
                busy,
                with_sheet,
            };
            let report = bench::run(&options)?;
            print!("{}", bench::table(&report));
            if let Some(path) = json {
                println!("written: {}", path.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        Commands::Sim {
            family: Some(family),
            scenes,
            out,
            truth_only,
            ..
        } => {
            let family = family::Family::load(&family)?;
            for k in 0..scenes {
                let scene = family.draw(k, &out.join("scenes"))?;
                println!("scene {k}: {} ({})", scene.path.display(), scene.summary);
                let name = scene
                    .path
                    .file_stem()
                    .map(|s| s.to_string_lossy().into_owned())
                    .unwrap_or_default();
                if truth_only {
                    sgloc_sim::dataset::write_truth(
                        &sgloc_sim::Simulator::load(&scene.path)?,
                        &out.join(&name),
                    )?;
                } else {
                    sim(&scene.path, &out.join(&name))?;
                }
            }
            Ok(ExitCode::SUCCESS)
        }
        Commands::Sim {
            scenario,
            out,
            truth_only: true,
            family: None,
            ..
        } => {
            let frames =
                sgloc_sim::dataset::write_truth(&sgloc_sim::Simulator::load(&scenario)?, &out)?;
            println!(
                "written: {} (the truth of {frames} frames, the gait events, the scenario)",
                out.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Commands::Sim {
            scenario,
            out,
            truth_only: false,
            family: None,
            ..
        } => sim(&scenario, &out),
        Commands::ServeRtsp {
            scenario,
            port,
            address,
            gop,
            bitrate_kbps,
            clock,
            resume,
        } => {
            serve_rtsp::serve(&serve_rtsp::ServeOptions {
                scenario,
                port,
                address,
                gop,
                bitrate_kbps,
                clock,
                resume,
            })?;
            Ok(ExitCode::SUCCESS)
        }
        Commands::CalibrateIntrinsics {
            chessboard: board,
            square,
            fix_aspect_ratio,
            lens,
            output,
            corners,
            images,
        } => {
            let corners = corners
                .as_deref()
                .map(chessboard::CornerFile::load)
                .transpose()?;
            let c = chessboard::calibrate(
                board,
                square,
                fix_aspect_ratio,
                lens,
                &images,
                corners.as_ref(),
            )?;
            for path in &c.rejected {
                eprintln!(
                    "rejected: {}: chessboard {}x{} not found",
                    path.display(),
                    board.cols,
                    board.rows
                );
            }
            for (path, e) in &c.per_view_px {
                println!("view {} reprojection_error_px {e:.9}", path.display());
            }
            let k = &c.camera;
            println!(
                "fx {:.12} fy {:.12} cx {:.12} cy {:.12}",
                k.fx, k.fy, k.cx, k.cy
            );
            println!("lens_model {}", k.distortion.model().name());
            println!("models_tried {}", chessboard::describe_trials(&c.trials));
            println!("distortion {:?}", k.distortion.to_vec());
            println!(
                "avg_reprojection_error_px {:.12}",
                c.avg_reprojection_error_px
            );
            std::fs::write(
                &output,
                chessboard::calibration_yaml(&c, board, square, fix_aspect_ratio),
            )
            .with_context(|| format!("cannot write {}", output.display()))?;
            println!("written: {}", output.display());
            Ok(ExitCode::SUCCESS)
        }
        Commands::Lenses {
            family,
            first,
            lenses,
            json,
        } => {
            lenses::print(&lenses::run(&lenses::LensOptions {
                family,
                first,
                lenses,
                json,
            })?);
            Ok(ExitCode::SUCCESS)
        }
        Commands::Corners {
            views,
            seed,
            sides,
            max_obliquity,
            resolution,
            hfov,
            k1,
            no_lens,
            json,
        } => {
            let (width_px, height_px) = bench::parse_resolution(&resolution)?;
            let options = corners::CornerOptions {
                views,
                seed,
                sides_px: corners::parse_sides(&sides)?,
                max_obliquity_deg: max_obliquity,
                width_px,
                height_px,
                hfov_deg: hfov,
                k1,
                json,
                lens: !no_lens,
            };
            corners::print(&corners::run(&options)?);
            Ok(ExitCode::SUCCESS)
        }
        Commands::Pose {
            camera,
            chessboard: board,
            square,
            corners,
            images,
        } => {
            let corners = corners
                .as_deref()
                .map(chessboard::CornerFile::load)
                .transpose()?;
            for (path, solution) in
                chessboard::pose(&camera, board, square, &images, corners.as_ref())?
            {
                println!("{}", chessboard::format_pose_line(&path, &solution));
            }
            Ok(ExitCode::SUCCESS)
        }
    }
}

fn sim(scenario: &Path, out: &Path) -> Result<ExitCode> {
    let started = std::time::Instant::now();
    let cached = sgloc_sim::dataset::CachedSession::new(sgloc_sim::Simulator::load(scenario)?);
    let s = cached.sim.scenario();
    eprintln!(
        "sgloc sim: {} ({}): {} frames of {}x{}, {} calibration views; cache {}",
        s.name,
        scenario.display(),
        cached.sim.frame_count(),
        s.camera.width_px,
        s.camera.height_px,
        s.calibration.views,
        cached.dir.display()
    );
    let mut bar = progress::Bar::new("rendering");
    let summary = sgloc_sim::dataset::write_dataset(&cached, out, &mut |done, total| {
        bar.update(done, total)
    })?;
    bar.finish();
    let seconds = started.elapsed().as_secs_f64();
    println!(
        "written: {} ({} frames, {} rendered now, {} calibration views, {:.1} MB, {seconds:.1} s)",
        out.display(),
        summary.frames,
        summary.rendered,
        summary.calibration_views,
        summary.bytes as f64 / 1e6
    );
    Ok(ExitCode::SUCCESS)
}

/// A run id under the pipeline's recordings directory, or a run directory.
fn run_dir_of(run: &str, config: &Path) -> Result<PathBuf> {
    let as_dir = PathBuf::from(run);
    if as_dir.is_dir() {
        return Ok(as_dir);
    }
    let recordings = if config.exists() {
        sgloc_runtime::PipelineConfig::load(config)?.recordings_dir()
    } else {
        PathBuf::from("recordings")
    };
    Ok(recordings.join(run))
}

fn view(run: &str, config: &Path) -> Result<ExitCode> {
    let run_dir = run_dir_of(run, config)?;
    // A run whose launcher was killed left segments without their footer: given now, unless
    // the run is still live (its newest segments are being written).
    let run_id = run_dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    if run_dir.is_dir() && !sgloc_runtime::shm::run_is_live(&run_id) {
        let changed = sgloc_runtime::recording::finalize_ended_run(&run_dir)?;
        if changed > 0 {
            eprintln!(
                "sgloc: gave {changed} recording files of {} their footer",
                run_dir.display()
            );
        }
    }
    let files = sgloc_runtime::recording::run_recordings(&run_dir)?;
    if files.is_empty() {
        bail!("no .rrd files in {}", run_dir.display());
    }
    // Every segment of every stage attempt carries the run's application and recording id:
    // the viewer shows them all as one recording, on one `frame` timeline.
    eprintln!(
        "sgloc: opening {} recording files of {}",
        files.len(),
        run_dir.display()
    );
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

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::CommandFactory;

    /// `sgloc --help` is how an operator finds a command: each says what it does, in its own words.
    #[test]
    fn every_command_says_what_it_does() {
        let cli = Cli::command();
        let mut abouts = std::collections::HashSet::new();
        for command in cli.get_subcommands() {
            let about = command
                .get_about()
                .map(|a| a.to_string())
                .unwrap_or_default();
            assert!(
                !about.is_empty(),
                "`sgloc {}` has no description",
                command.get_name()
            );
            assert!(
                abouts.insert(about.clone()),
                "`sgloc {}` has another command's description: {about}",
                command.get_name()
            );
        }
    }
}
