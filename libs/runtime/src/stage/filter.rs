//! The filter loop: a stage with inputs waits on their listeners in a WaitSet and hands each
//! sample to its handler, each input by its delivery (the newest frame, or every sample).

use super::*;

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
    pub(super) fn at(&mut self, sequence: u64, passed_over: bool, end_of_stream: bool) -> std::ops::Range<u64> {
        let skipped = match self.last_taken {
            Some(last) if sequence > last => last + 1..sequence + u64::from(passed_over || end_of_stream),
            None if passed_over => sequence..sequence + 1,
            _ => 0..0,
        };
        self.last_taken = Some(self.last_taken.map_or(sequence, |last| last.max(sequence)));
        skipped
    }
}

/// Most skipped frames of one gap marked in the recording one by one (a stream that jumped).
pub(super) const MAX_SKIPS_MARKED: usize = 256;

/// Most samples of one every-sample input handled before the loop looks at its other inputs,
/// its heartbeat and stop requests again.
pub(super) const EVERY_PER_PASS: usize = 16;

pub(super) fn run_filter<S: Filter>(
    stage: &mut S,
    ctx: &mut Context,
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
    let _tick = ws.attach_interval(SAFETY_TICK).map_err(|e| anyhow!("cannot attach interval: {e:?}"))?;
    let mut progress: Vec<InputProgress> = inputs
        .iter()
        .map(|input| InputProgress {
            ended: input.side,
            silent: false,
            last_sample: Instant::now(),
            newest: None,
            skips: SkipCount::default(),
        })
        .collect();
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
            end_stage(stage, ctx);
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
            let (index, feedback, newest_only) = (input.index, input.feedback, input.delivery == Delivery::Newest);
            // A controller's samples carry its own counter and clock, not a frame's.
            let on_frame_clock = input.clock == MessageClock::Frame;
            let port = input.port.as_ref();
            let name = port.port();
            let (ended, newest, skips) = (&mut progress.ended, &mut progress.newest, &mut progress.skips);
            let receipt = port.take(input.delivery, EVERY_PER_PASS, &mut |taken| {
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
                    Taken::PassedOver { sequence } => skipped(ctx, sequence, true, false),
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
                        let started = monotonic_ns();
                        let mut sample = sample;
                        sample.port = S::INPUTS[index].name;
                        let handled = stage.on_input(ctx, sample);
                        ctx.stats.process.push(sequence, monotonic_ns() - started);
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
                ctx.warn(&format!("input `{name}` (topic `{}`) silent for {upstream_timeout:?}", port.topic()));
            }
        }
        if progress.iter().all(|p| p.ended) {
            if main_ended_at.is_none() {
                // What waits for inputs that will not come goes on now, so the feedback on it
                // can come back.
                if let Err(e) = stage.on_inputs_ended(ctx) {
                    ctx.error(&format!("at the end of the inputs: {e:#}"));
                }
            }
            // Feedback on the last frame may still be on its way back: wait for it, briefly.
            let since = *main_ended_at.get_or_insert_with(Instant::now);
            let streams = || inputs.iter().zip(progress.iter());
            // The last frame: a controller's counter is not one.
            let main_last = streams().filter(|(i, _)| !i.side && i.clock == MessageClock::Frame).filter_map(|(_, p)| p.newest).max();
            let waiting: Vec<&str> = streams()
                .filter(|(i, p)| i.feedback && main_last.is_some_and(|m| p.newest.is_none_or(|n| n < m)))
                .map(|(i, _)| i.port.port())
                .collect();
            if waiting.is_empty() || since.elapsed() >= FEEDBACK_GRACE {
                if !waiting.is_empty() {
                    ctx.warn(&format!("ending without the feedback on the last frame from {waiting:?} ({FEEDBACK_GRACE:?})"));
                }
                ctx.stop_heartbeat();
                end_stage(stage, ctx);
                finish_outputs(ctx, last, upstream_timeout)?;
                return Ok(Ending::EndOfStream);
            }
        }
    }
}

/// How long a stage whose inputs ended waits for feedback on its last frame.
pub const FEEDBACK_GRACE: Duration = Duration::from_secs(2);
