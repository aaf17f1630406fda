//! The filter loop: a stage with inputs waits on their listeners in a WaitSet and hands each
//! sample to its handler, each input by its delivery (the newest frame, or every sample).

use super::context::Context;
use super::outputs::{end_stage, finish_outputs, SAFETY_TICK};
use super::spec::Filter;
use super::waiting::{is_signal, waitset, Ending};
use crate::handles::Inputs;
use crate::ports::{drain_wakeups, Delivery, InputPort, Taken};
use anyhow::{anyhow, Result};
use iceoryx2::prelude::CallbackProgression;
use sgloc_msgs::{monotonic_ns, MessageClock};
use std::time::{Duration, Instant};

/// One connected input of a filter stage, as declared.
pub(super) struct Input {
    /// The port's place in `S::INPUTS` (what `on_input` is told).
    pub(super) index: usize,
    pub(super) port: Box<dyn InputPort>,
    /// Side inputs never hold the stage open.
    pub(super) side: bool,
    pub(super) feedback: bool,
    pub(super) delivery: Delivery,
    pub(super) clock: MessageClock,
}

impl Input {
    /// A frame-by-frame input the stage is driven by (not a side input, feedback or the
    /// controller's clock): where faults are cued and what a restart takes up.
    fn is_main(&self) -> bool {
        !self.side && !self.feedback && self.clock == MessageClock::Frame
    }
}

/// What the filter loop keeps of one input's stream. Apart from `Input` because the WaitSet's
/// guards borrow the ports for the whole loop, while this changes with every sample.
pub(super) struct InputProgress {
    pub(super) ended: bool,
    /// Warned about as silent (and not heard from since).
    pub(super) silent: bool,
    pub(super) last_sample: Instant,
    /// The newest frame it delivered.
    pub(super) newest: Option<u64>,
    pub(super) skips: SkipCount,
    /// A per-frame main input (`InputPort::resumable`): what the stage takes up after a
    /// restart, and drops when handed twice.
    pub(super) resumes: bool,
    /// A restarted attempt taking up the history: every sample after the one its previous
    /// attempt finished is handled, none passed over, until the queue is drained.
    pub(super) catch_up: Option<Option<u64>>,
    /// The newest sample taken (a repeat of it or of an older one is dropped).
    pub(super) last_taken: Option<u64>,
}

/// Counts the frames of a newest-only input's stream the stage does not handle, from their
/// sequence numbers (a frame stream numbers its frames one by one).
#[derive(Debug, Default)]
pub(super) struct SkipCount {
    /// The last sequence taken off the queue, handled or passed over.
    pub(super) last_taken: Option<u64>,
}

impl SkipCount {
    /// The frames not handled, found as `sequence` is taken: those between it and the last one
    /// taken (overwritten in the queue while the stage was busy), and itself when it is passed
    /// over. End of stream repeats the last frame's sequence, so there only the frames after
    /// the last one taken count.
    pub(super) fn at(
        &mut self,
        sequence: u64,
        passed_over: bool,
        end_of_stream: bool,
    ) -> std::ops::Range<u64> {
        let skipped = match self.last_taken {
            Some(last) if sequence > last => {
                last + 1..sequence + u64::from(passed_over || end_of_stream)
            }
            None if passed_over => sequence..sequence + 1,
            _ => 0..0,
        };
        self.last_taken = Some(self.last_taken.map_or(sequence, |last| last.max(sequence)));
        skipped
    }
}

/// Most samples of one every-sample input handled before the loop looks at its other inputs,
/// its heartbeat and stop requests again.
pub(super) const EVERY_PER_PASS: usize = 16;

pub(super) fn run_filter<S: Filter>(
    stage: &mut S,
    ctx: &mut Context,
    out: &S::Outputs,
    inputs: &[Input],
    upstream_timeout: Duration,
) -> Result<Ending> {
    let ws = waitset()?;
    let _guards = inputs
        .iter()
        .map(|input| {
            ws.attach_notification(input.port.listener())
                .map_err(|e| anyhow!("cannot wait on `{}`: {e:?}", input.port.topic()))
        })
        .collect::<Result<Vec<_>>>()?;
    let _tick = ws
        .attach_interval(SAFETY_TICK)
        .map_err(|e| anyhow!("cannot attach interval: {e:?}"))?;
    // What the previous attempt finished, so this one takes up the rest from the history.
    let path = crate::resume::resume_path(&ctx.run_dir, &ctx.stage);
    let previous = if ctx.attempt > 0 {
        crate::resume::read(&path).unwrap_or_else(|e| {
            ctx.warn(&format!("{e:#}: taking up every sample the history holds"));
            None
        })
    } else {
        None
    };
    let sends_frames = ctx.connected().any(|o| o.resumable());
    let mut progress: Vec<InputProgress> = inputs
        .iter()
        .map(|input| {
            let resumes = input.port.resumable() && input.is_main();
            let catch_up = (resumes && ctx.attempt > 0).then(|| {
                previous
                    .as_ref()
                    .and_then(|p| p.finished(input.index, sends_frames))
            });
            InputProgress {
                ended: input.side,
                silent: false,
                last_sample: Instant::now(),
                newest: None,
                skips: SkipCount::default(),
                resumes,
                catch_up,
                last_taken: None,
            }
        })
        .collect();
    ctx.resume = Some(crate::resume::ResumeLog::open(
        &path,
        previous.unwrap_or_default(),
    )?);
    let mut last = (0u64, 0u64);
    // When the main inputs all ended, and whether the last pass left samples waiting.
    let mut main_ended_at: Option<Instant> = None;
    let mut more = false;
    loop {
        let idle_since = monotonic_ns();
        // Samples left waiting: look for stop requests and go on at once.
        let timeout = if more { Duration::ZERO } else { Duration::MAX };
        let result = ws
            .wait_and_process_once_with_timeout(|_| CallbackProgression::Continue, timeout)
            .map_err(|e| anyhow!("WaitSet failed: {e:?}"))?;
        let woke = monotonic_ns();
        ctx.beat();
        if is_signal(&result) {
            ctx.stop_heartbeat();
            end_stage(stage, ctx, out);
            return Ok(Ending::Signal);
        }
        for output in ctx.connected() {
            output.refresh();
        }
        more = false;
        // Every wake-up (a sample or the safety tick) reads every input: a sample whose
        // wake-up was lost is taken at the latest on the next tick.
        for (input, progress) in inputs.iter().zip(progress.iter_mut()) {
            drain_wakeups(input.port.as_ref());
            let catching_up = progress.catch_up.is_some();
            // Catching up, every sample after the finished one is handled, in order.
            let delivery = if catching_up {
                Delivery::Every
            } else {
                input.delivery
            };
            let (index, feedback, newest_only) =
                (input.index, input.feedback, delivery == Delivery::Newest);
            // A controller's samples carry its own counter and clock, not a frame's.
            let on_frame_clock = input.clock == MessageClock::Frame;
            let main = input.is_main();
            let port = input.port.as_ref();
            let name = port.port();
            let resumes = progress.resumes;
            let finished = progress.catch_up.flatten();
            let mut taken_up: Vec<u64> = Vec::new();
            let (ended, newest, skips, last_taken) = (
                &mut progress.ended,
                &mut progress.newest,
                &mut progress.skips,
                &mut progress.last_taken,
            );
            let receipt = port.take(delivery, EVERY_PER_PASS, &mut |taken| {
                // A sample the previous attempt finished, or one handed twice (an upstream
                // that died between sending it and noting it sent sends it again): dropped.
                if let (true, Taken::Sample(sample)) = (resumes, &taken) {
                    if !sample.end_of_stream {
                        if catching_up && finished.is_some_and(|f| sample.sequence <= f) {
                            return;
                        }
                        if last_taken.is_some_and(|l| sample.sequence <= l) {
                            ctx.warn(&format!("input `{name}`: frame {} handed again: dropped (it was taken already)", sample.sequence));
                            return;
                        }
                    }
                }
                let mut note_taken = |ctx: &mut Context, sequence: u64| {
                    if resumes {
                        *last_taken = Some(last_taken.map_or(sequence, |l| l.max(sequence)));
                        if let Some(resume) = &mut ctx.resume {
                            resume.state.note_taken(index, sequence);
                        }
                    }
                };
                let mut skipped = |ctx: &mut Context, sequence, passed_over, end_of_stream| {
                    if newest_only {
                        let frames = skips.at(sequence, passed_over, end_of_stream);
                        if !frames.is_empty() {
                            ctx.frames_skipped(name, frames);
                        }
                    }
                };
                match taken {
                    Taken::Bad(why) => {
                        ctx.stats.skipped += 1;
                        ctx.error(&format!("input `{name}`: skipped a bad sample: {why}"));
                    }
                    Taken::PassedOver { sequence } => {
                        skipped(ctx, sequence, true, false);
                        note_taken(ctx, sequence);
                    }
                    Taken::Sample(sample) if sample.end_of_stream => {
                        skipped(ctx, sample.sequence, false, true);
                        *ended = true;
                        last = (sample.sequence, sample.capture_time_ns);
                    }
                    Taken::Sample(sample) => {
                        let sequence = sample.sequence;
                        skipped(ctx, sequence, false, false);
                        *newest = (*newest).max(Some(sequence));
                        if !feedback && on_frame_clock {
                            last = (sequence, sample.capture_time_ns);
                        }
                        ctx.stats.count_received(name, &sample, idle_since, woke);
                        if newest_only {
                            // How old the frame is when its handling starts (both clocks REALTIME).
                            let age = crate::stats::realtime_ns().saturating_sub(sample.capture_time_ns);
                            ctx.stats.push_age(name, sequence, age);
                        }
                        if on_frame_clock {
                            ctx.set_frame_time(sequence, sample.capture_time_ns);
                        }
                        if main {
                            ctx.faults.at(sequence, crate::fault::Phase::Holding, &ctx.stage);
                        }
                        if catching_up {
                            taken_up.push(sequence);
                        }
                        let started = monotonic_ns();
                        let mut sample = sample;
                        sample.port = S::INPUTS[index].name;
                        let handled = <S::Input<'_> as Inputs>::of(&sample)
                            .and_then(|input| stage.on_input(ctx, out, input, &sample));
                        ctx.stats.process.push(sequence, monotonic_ns() - started);
                        if main {
                            ctx.faults.at(sequence, crate::fault::Phase::Handled, &ctx.stage);
                        }
                        note_taken(ctx, sequence);
                        if let Some(e) = ctx.resume.as_mut().and_then(|r| r.flush().err()) {
                            ctx.warn(&format!("{e:#}"));
                        }
                        if let Err(e) = handled {
                            ctx.stats.skipped += 1;
                            ctx.error(&format!("input `{name}`, frame {sequence}: skipped: {e:#}"));
                        }
                        // Busy is alive: the heartbeat goes on between handler calls, so only a
                        // single call longer than the liveness timeout reads as hung.
                        ctx.beat();
                    }
                }
            })?;
            more |= receipt.more;
            if !taken_up.is_empty() {
                ctx.info(&format!(
                    "input `{name}`: restarted, took up frames {taken_up:?} from the history (the previous attempt had finished {})",
                    finished.map_or("none".to_owned(), |f| format!("frame {f}"))
                ));
            }
            // The history comes with the first samples after the restart: once they are taken
            // and the queue is drained, the input's own delivery goes on.
            if catching_up && receipt.received > 0 && !receipt.more {
                progress.catch_up = None;
            }
            if receipt.received > 0 {
                progress.last_sample = Instant::now();
                if progress.silent {
                    progress.silent = false;
                    ctx.info(&format!("input `{name}` is back"));
                }
            } else if !progress.ended
                && !input.side
                && !progress.silent
                && progress.last_sample.elapsed() >= upstream_timeout
            {
                progress.silent = true;
                ctx.warn(&format!(
                    "input `{name}` (topic `{}`) silent for {upstream_timeout:?}",
                    port.topic()
                ));
            }
        }
        if progress.iter().all(|p| p.ended) {
            if main_ended_at.is_none() {
                // What waits for inputs that will not come goes on now, so the feedback on it
                // can come back.
                if let Err(e) = stage.on_inputs_ended(ctx, out) {
                    ctx.error(&format!("at the end of the inputs: {e:#}"));
                }
            }
            // Feedback on the last frame may still be on its way back: wait for it, briefly.
            let since = *main_ended_at.get_or_insert_with(Instant::now);
            let streams = || inputs.iter().zip(progress.iter());
            // The last frame: a controller's counter is not one.
            let main_last = streams()
                .filter(|(i, _)| !i.side && i.clock == MessageClock::Frame)
                .filter_map(|(_, p)| p.newest)
                .max();
            let waiting: Vec<&str> = streams()
                .filter(|(i, p)| {
                    i.feedback && main_last.is_some_and(|m| p.newest.is_none_or(|n| n < m))
                })
                .map(|(i, _)| i.port.port())
                .collect();
            if waiting.is_empty() || since.elapsed() >= FEEDBACK_GRACE {
                if !waiting.is_empty() {
                    ctx.warn(&format!("ending without the feedback on the last frame from {waiting:?} ({FEEDBACK_GRACE:?})"));
                }
                ctx.stop_heartbeat();
                end_stage(stage, ctx, out);
                finish_outputs(ctx, last, upstream_timeout)?;
                return Ok(Ending::EndOfStream);
            }
        }
    }
}

/// How long a stage whose inputs ended waits for feedback on its last frame.
pub const FEEDBACK_GRACE: Duration = Duration::from_secs(2);
