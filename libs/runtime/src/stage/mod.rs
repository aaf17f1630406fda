//! The stage loop, written once for every stage.
//!
//! A stage binary's `main` is `sgloc_runtime::run_filter_stage::<MyStage>()` (a stage with
//! inputs) or `run_source_stage` (one without). The runtime parses the
//! command line the launcher passes, loads the stage's section of `pipeline.toml`, opens the
//! iceoryx2 node and ports under the run's prefix and the Rerun recording, and then waits on
//! the input listeners (or a source's pacing) in a WaitSet until the stream ends or SIGTERM /
//! SIGINT arrives. It returns normally in every case, so the `.rrd` footer is written.

mod args;
mod context;
mod filter;
mod outputs;
mod run_id;
mod source;
mod spec;
mod waiting;

pub use crate::handles::PortSpec;
pub use args::StageArgs;
pub use context::{heartbeat_path, recording_path, Context, RestartState};
pub use filter::FEEDBACK_GRACE;
pub use run_id::new_run_id;
pub use spec::{
    validate_stage, Filter, Pacing, PortDescription, Produced, Source, Stage, StageDescription,
};

use crate::config::PipelineConfig;
use crate::handles::{same_ports, Inputs, OpenedOutputs, Outputs};
use crate::ports::{create_node, run_config, DEFAULT_MAX_FRAME_BYTES};
use crate::stats::StageStats;
use anyhow::{anyhow, Result};
use context::Segments;
use filter::{run_filter, Input};
use source::run_source;
use std::process::ExitCode;
use std::rc::Rc;
use std::time::{Duration, Instant};
use waiting::Ending;

/// `main` of a stage with inputs.
pub fn run_filter_stage<S: Filter>() -> ExitCode {
    const {
        assert!(
            !S::INPUTS.is_empty(),
            "a filter stage declares inputs (a stage without is a Source)"
        );
        assert!(
            same_ports(S::INPUTS, <S::Input<'static> as Inputs<'static>>::PORTS),
            "the stage's Input enum must have a variant for each port of INPUTS, and no other"
        )
    };
    run_stage::<S>(Drive {
        max_frame_bytes: |_| DEFAULT_MAX_FRAME_BYTES,
        run: run_filter::<S>,
    })
}

/// `main` of a stage without inputs.
pub fn run_source_stage<S: Source>() -> ExitCode {
    const {
        assert!(
            S::INPUTS.is_empty(),
            "a source stage declares no inputs (a stage with them is a Filter)"
        )
    };
    run_stage::<S>(Drive {
        max_frame_bytes: S::max_frame_bytes,
        run: |stage, ctx, out, _, timeout| run_source(stage, ctx, out, timeout),
    })
}

/// The loop that drives a stage: (stage, context, its outputs, its connected inputs, the
/// upstream timeout).
type Loop<S> =
    fn(&mut S, &mut Context, &<S as Stage>::Outputs, &[Input], Duration) -> Result<Ending>;

/// What the loop that drives a stage needs of it beyond `Stage`.
struct Drive<S: Stage> {
    max_frame_bytes: fn(&S) -> usize,
    run: Loop<S>,
}

fn run_stage<S: Stage>(drive: Drive<S>) -> ExitCode {
    const {
        assert!(
            same_ports(S::OUTPUTS, S::Outputs::PORTS),
            "the stage's Outputs struct must have a field for each port of OUTPUTS, and no other"
        )
    };
    // Install iceoryx2's SIGTERM/SIGINT handler now (it is lazy): a stop request during start-up
    // must end the stage by returning, with its recording's footer, not by the default action.
    let _ = iceoryx2_bb_posix::signal::SignalHandler::termination_requested();
    if std::env::args().skip(1).eq(["--describe".to_owned()]) {
        match serde_json::to_string(&StageDescription::of::<S>()) {
            Ok(json) => {
                println!("{json}");
                return ExitCode::SUCCESS;
            }
            Err(e) => {
                eprintln!("--describe: {e}");
                return ExitCode::FAILURE;
            }
        }
    }
    let args = match StageArgs::parse(std::env::args().skip(1)) {
        Ok(args) => args,
        Err(e) => {
            eprintln!("{e:#}");
            return ExitCode::from(2);
        }
    };
    let (config, params) = match PipelineConfig::load(&args.config)
        .and_then(|c| validate_stage::<S>(&c, &args.stage).map(|p| (c, p)))
    {
        Ok(loaded) => loaded,
        Err(e) => {
            eprintln!("[{}] config error: {e}", args.stage);
            if args.check_config {
                println!("{}", e.to_json());
            }
            return ExitCode::from(2);
        }
    };
    if args.check_config {
        return ExitCode::SUCCESS;
    }
    match run_loaded::<S>(&args, config, params, drive) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("[{}] fatal: {e:#}", args.stage);
            ExitCode::FAILURE
        }
    }
}

fn run_loaded<S: Stage>(
    args: &StageArgs,
    config: PipelineConfig,
    params: S::Params,
    drive: Drive<S>,
) -> Result<()> {
    crate::memory::keep_freed_memory();
    let section = config.stage(&args.stage)?.clone();
    let run_dir = config.recordings_dir().join(&args.run_id);
    std::fs::create_dir_all(&run_dir).map_err(|e| {
        anyhow!(
            "cannot create recordings directory {}: {e}",
            run_dir.display()
        )
    })?;
    let rrd = recording_path(&run_dir, &args.stage, args.attempt);
    let builder = rerun::RecordingStreamBuilder::new(
        rerun::ApplicationId::try_from(config.run.application_id.clone())
            .map_err(|e| anyhow!("run.application_id: {e}"))?,
    )
    .recording_id(args.run_id.as_str())
    .batcher_config(rerun::log::ChunkBatcherConfig {
        flush_tick: Duration::from_millis(config.run.record_flush_ms),
        ..rerun::log::ChunkBatcherConfig::DEFAULT
    });
    let viewer = args
        .viewer
        .as_ref()
        .map(|url| {
            url.parse::<rerun::external::re_uri::ProxyUri>()
                .map_err(|e| anyhow!("--viewer {url}: {e}"))
        })
        .transpose()?;
    let file = crate::recording::open_segment(&rrd)
        .map_err(|e| anyhow!("cannot open recording {}: {e}", rrd.display()))?;
    let rec = match &viewer {
        None => builder.set_sinks((file,)),
        // The file as always, and the live stream beside it.
        Some(uri) => builder.set_sinks((file, rerun::sink::GrpcSink::new(uri.clone()))),
    }
    .map_err(|e| anyhow!("cannot open recording {}: {e}", rrd.display()))?;
    let segment_minutes = config.run.segment_minutes;
    let segments = (segment_minutes > 0.0).then(|| Segments {
        every: Duration::from_secs_f64(segment_minutes * 60.0),
        started: Instant::now(),
        index: 0,
        viewer,
    });
    let iox_config = run_config(&args.run_id)?;
    let node = create_node(&args.stage, &iox_config)?;
    let upstream_timeout = Duration::from_millis(config.run.upstream_timeout_ms.max(1));

    let mut ctx = Context {
        stage: args.stage.clone(),
        run_id: args.run_id.clone(),
        config,
        rec,
        run_dir: run_dir.clone(),
        attempt: args.attempt,
        outputs: Rc::from(Vec::new()),
        last_sent: None,
        log_entity: format!("logs/{}", args.stage),
        stats: StageStats::new(&args.stage, args.attempt),
        heartbeat: None,
        segments,
        vitals: None,
        populated: Default::default(),
        populate_at: Instant::now(),
        resume: None,
        kept_key: None,
        faults: crate::fault::FaultPlan::from_env(&args.stage, args.attempt)?,
    };
    ctx.info(&format!(
        "stage `{}` ({}) attempt {} of run {}, recording to {}",
        args.stage,
        section.exe,
        args.attempt,
        args.run_id,
        rrd.display()
    ));
    let mut stage = S::new(params, &mut ctx)?;
    let mut outputs = Vec::new();
    for spec in S::OUTPUTS {
        outputs.push(match section.outputs.get(spec.name) {
            Some(topic) => Some((spec.open_output)(
                &node,
                topic,
                (drive.max_frame_bytes)(&stage),
                ctx.config.consumers_of(topic),
            )?),
            None => None,
        });
    }
    ctx.outputs = outputs.into();
    // Resolved once: the stage sends through typed fields, looking nothing up per sample.
    let out = S::Outputs::resolve(&OpenedOutputs {
        specs: S::OUTPUTS,
        ports: &ctx.outputs,
    })?;
    stage.on_start(&mut ctx, &out)?;
    // Inputs keep their declared index, so `on_input` knows which port a sample came from.
    let mut inputs: Vec<Input> = Vec::new();
    for (index, spec) in S::INPUTS.iter().enumerate() {
        if let Some(topic) = section.inputs.get(spec.name) {
            inputs.push(Input {
                index,
                port: (spec.open_input)(&node, spec.name, topic, ctx.config.consumers_of(topic))?,
                side: spec.side,
                feedback: spec.feedback,
                delivery: spec.delivery,
                clock: spec.clock,
            });
        }
    }
    ctx.populate_shared_memory();
    ctx.start_heartbeat()?;

    let outcome = (drive.run)(&mut stage, &mut ctx, &out, &inputs, upstream_timeout);
    match &outcome {
        Ok(Ending::EndOfStream) => ctx.info("end of stream: finished"),
        Ok(Ending::Signal) => ctx.info("termination requested: stopping"),
        Err(e) => ctx.error(&format!("stopping on error: {e:#}")),
    }
    drop(stage);
    drop(out);
    if let Err(e) = ctx.stats.write(&run_dir) {
        ctx.warn(&format!(
            "cannot write the stage's measurements under {}: {e:#}",
            run_dir.display()
        ));
    }
    // The footer is written when the stream is dropped; flush first so nothing is lost.
    let _ = ctx.rec.flush_blocking();
    outcome.map(|_| ())
}

#[cfg(test)]
mod tests {
    use super::filter::SkipCount;
    use super::*;
    use crate::ports::Delivery;
    use std::path::Path;

    #[test]
    fn args_parse() {
        let a = StageArgs::parse(
            [
                "--config",
                "p.toml",
                "--stage",
                "detect",
                "--run-id",
                "r1",
                "--attempt",
                "2",
            ]
            .map(String::from),
        )
        .unwrap();
        assert_eq!(a.stage, "detect");
        assert_eq!(a.attempt, 2);
        assert!(!a.check_config);
        assert!(StageArgs::parse(["--stage", "x"].map(String::from)).is_err());
        assert!(StageArgs::parse(["--bogus"].map(String::from)).is_err());
    }

    #[test]
    fn skipped_frames_are_the_gaps_and_the_passed_over() {
        let mut skips = SkipCount::default();
        // The first frame taken: nothing before it is counted (a restart starts mid-stream).
        assert!(skips.at(5, false, false).is_empty());
        assert!(skips.at(6, false, false).is_empty());
        // 7 and 8 were overwritten in the queue, 9 is passed over for 10.
        assert_eq!(skips.at(9, true, false), 7..10);
        assert!(skips.at(10, false, false).is_empty());
        // End of stream repeats the last frame's sequence: 11 and 12 never came out.
        assert_eq!(skips.at(12, false, true), 11..13);
        let mut all_taken = SkipCount::default();
        for (sequence, end) in [(0, false), (1, false), (1, true)] {
            assert!(all_taken.at(sequence, false, end).is_empty());
        }
        // A sequence that goes back (it cannot on one stream) counts nothing, and the count
        // goes on from the newest.
        assert!(all_taken.at(0, false, false).is_empty());
        assert_eq!(all_taken.at(3, false, false), 2..3);
        // The very first frame passed over counts.
        assert_eq!(SkipCount::default().at(4, true, false), 4..5);
    }

    #[test]
    fn ports_declare_their_delivery() {
        assert_eq!(PortSpec::frames("frames").delivery, Delivery::Newest);
        assert_eq!(
            PortSpec::frames("frames").every_sample().delivery,
            Delivery::Every
        );
        let message = PortSpec::message::<sgloc_msgs::MarkerDetections>("detections");
        assert_eq!(message.delivery, Delivery::Every);
        assert_eq!(message.newest_only().side().delivery, Delivery::Newest);
    }

    #[test]
    fn restart_recordings_do_not_overwrite() {
        let dir = Path::new("rec/run1");
        assert_eq!(recording_path(dir, "detect", 0), dir.join("detect.rrd"));
        assert_eq!(
            recording_path(dir, "detect", 1),
            dir.join("detect.restart1.rrd")
        );
    }
}
