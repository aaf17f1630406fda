//! The source loop: a stage without inputs produces samples at its pacing, once its readers
//! are there.

use super::context::Context;
use super::outputs::{drain_acks, end_stage, finish_outputs, SAFETY_TICK};
use super::spec::{Pacing, Produced, Source};
use super::waiting::{is_signal, waitset, Ending};
use crate::ports::{Ipc, OutputPort};
use anyhow::{anyhow, Result};
use iceoryx2::prelude::*;
use sgloc_msgs::monotonic_ns;
use std::time::{Duration, Instant};

/// Waits (bounded) until every output has as many readers as the pipeline declares; true when
/// a termination signal arrived meanwhile.
pub(super) fn wait_for_readers(
    ws: &WaitSet<Ipc>,
    ctx: &mut Context,
    timeout: Duration,
    what: &str,
) -> Result<bool> {
    let pending = |ctx: &Context| -> Vec<String> {
        ctx.connected()
            .filter(|o| o.subscriber_count() < ctx.config.consumers_of(o.topic()))
            .map(|o| o.topic().to_owned())
            .collect()
    };
    if pending(ctx).is_empty() {
        return Ok(false);
    }
    let _poll = ws
        .attach_interval(Duration::from_millis(20))
        .map_err(|e| anyhow!("cannot attach interval: {e:?}"))?;
    let started = Instant::now();
    loop {
        let missing = pending(ctx);
        if missing.is_empty() {
            return Ok(false);
        }
        ctx.beat(); // waiting for a restarting reader is progress
        if started.elapsed() > timeout {
            ctx.warn(&format!("{what} without all readers of {missing:?}"));
            return Ok(false);
        }
        let result = ws
            .wait_and_process_once(|_| {
                // Stale acknowledgements would keep the listeners readable and spin this wait.
                for output in ctx.connected() {
                    drain_acks(output);
                }
                CallbackProgression::Continue
            })
            .map_err(|e| anyhow!("WaitSet failed: {e:?}"))?;
        if is_signal(&result) {
            return Ok(true);
        }
    }
}

pub(super) fn run_source<S: Source>(
    stage: &mut S,
    ctx: &mut Context,
    out: &S::Outputs,
    upstream_timeout: Duration,
) -> Result<Ending> {
    let ws = waitset()?;
    // Frames sent before every reader is connected would be lost (history 0): wait for them.
    if wait_for_readers(&ws, ctx, upstream_timeout, "starting")? {
        end_stage(stage, ctx, out);
        return Ok(Ending::Signal);
    }

    let mut last = (0u64, 0u64);
    let produce = |stage: &mut S, ctx: &mut Context| -> Result<Option<Produced>> {
        if let Some((sequence, _)) = ctx.last_sent {
            ctx.faults
                .at(sequence + 1, crate::fault::Phase::Holding, &ctx.stage);
        }
        let started = monotonic_ns();
        match stage.produce(ctx, out) {
            Ok(produced) => {
                if let (Produced::Sent, Some((sequence, _))) = (produced, ctx.last_sent) {
                    ctx.stats.process.push(sequence, monotonic_ns() - started);
                    ctx.faults
                        .at(sequence, crate::fault::Phase::Handled, &ctx.stage);
                }
                Ok(Some(produced))
            }
            Err(e) => {
                ctx.stats.skipped += 1;
                ctx.error(&format!("{e:#}"));
                Ok(None)
            }
        }
    };
    match stage.pacing() {
        Pacing::Interval(period) => {
            let _tick = ws
                .attach_interval(period)
                .map_err(|e| anyhow!("cannot attach interval: {e:?}"))?;
            loop {
                let result = ws
                    .wait_and_process_once(|_| CallbackProgression::Continue)
                    .map_err(|e| anyhow!("WaitSet failed: {e:?}"))?;
                ctx.beat();
                if is_signal(&result) {
                    ctx.stop_heartbeat();
                    end_stage(stage, ctx, out);
                    return Ok(Ending::Signal);
                }
                if let Some(Produced::Exhausted) = produce(stage, ctx)? {
                    break;
                }
                last = ctx.last_sent.unwrap_or(last);
            }
        }
        Pacing::Downstream => {
            let all_outputs = std::rc::Rc::clone(&ctx.outputs);
            let outputs: Vec<&dyn OutputPort> =
                all_outputs.iter().filter_map(|o| o.as_deref()).collect();
            let _guards = outputs
                .iter()
                .map(|o| {
                    ws.attach_notification(o.consumed_listener())
                        .map_err(|e| anyhow!("cannot wait on readers of `{}`: {e:?}", o.topic()))
                })
                .collect::<Result<Vec<_>>>()?;
            // Wakes the loop when nothing else does: a source with nothing to give (a camera
            // reconnecting) retries, and a reader that died is noticed by its count.
            let _tick = ws
                .attach_interval(SAFETY_TICK)
                .map_err(|e| anyhow!("cannot attach interval: {e:?}"))?;
            // Per output: acknowledgements still owed for the sample in flight.
            let mut owed: Vec<u64> = vec![0; outputs.len()];
            // When the sample in flight was sent or a reader last acknowledged it; the time
            // is ours, not a WaitSet deadline's (a lost wake-up would fake a silent reader).
            let mut progress = Instant::now();
            loop {
                if owed.iter().all(|&n| n == 0) {
                    // A reader that is restarting would miss what is sent now: wait for it.
                    if wait_for_readers(&ws, ctx, upstream_timeout, "going on")? {
                        end_stage(stage, ctx, out);
                        return Ok(Ending::Signal);
                    }
                    let readers: Vec<u64> = outputs
                        .iter()
                        .map(|o| o.subscriber_count() as u64)
                        .collect();
                    let produced = produce(stage, ctx)?;
                    last = ctx.last_sent.unwrap_or(last);
                    match produced {
                        Some(Produced::Exhausted) => break,
                        Some(Produced::Sent) => {
                            owed = readers;
                            progress = Instant::now();
                            if owed.iter().all(|&n| n == 0) {
                                continue; // nobody reads this topic: nothing to wait for
                            }
                        }
                        Some(Produced::Nothing) | None => {} // wait for the next tick
                    }
                }
                let result = ws
                    .wait_and_process_once(|_| CallbackProgression::Continue)
                    .map_err(|e| anyhow!("WaitSet failed: {e:?}"))?;
                ctx.beat();
                if is_signal(&result) {
                    ctx.stop_heartbeat();
                    end_stage(stage, ctx, out);
                    return Ok(Ending::Signal);
                }
                // Whatever woke the loop, take every acknowledgement that arrived.
                for (n, output) in owed.iter_mut().zip(outputs.iter()) {
                    let acks = drain_acks(*output);
                    if acks > 0 {
                        progress = Instant::now();
                    }
                    *n = n.saturating_sub(acks);
                }
                // A reader that died owes nothing.
                for (n, output) in owed.iter_mut().zip(outputs.iter()) {
                    *n = (*n).min(output.subscriber_count() as u64);
                }
                if owed.iter().any(|&n| n > 0) && progress.elapsed() >= upstream_timeout {
                    ctx.warn(&format!(
                        "a reader did not take frame {} within {upstream_timeout:?}; going on",
                        last.0
                    ));
                    owed.iter_mut().for_each(|n| *n = 0);
                }
            }
        }
    }
    ctx.stop_heartbeat();
    // A source flushes what it holds (its image log) before end of stream goes downstream,
    // as a filter does.
    end_stage(stage, ctx, out);
    finish_outputs(ctx, last, upstream_timeout)?;
    Ok(Ending::EndOfStream)
}
