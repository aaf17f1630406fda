//! A stage's end: its last hooks, and its outputs' end of stream once every reader took it.

use super::context::Context;
use super::spec::Stage;
use crate::ports::OutputPort;
use anyhow::{anyhow, Result};
use std::time::{Duration, Instant};

pub(super) fn end_stage<S: Stage>(stage: &mut S, ctx: &mut Context, out: &S::Outputs) {
    if let Err(e) = stage.on_end(ctx, out) {
        ctx.error(&format!("at the end: {e:#}"));
    }
}

/// Sends end-of-stream on every output and waits (bounded) until readers took it, so the
/// last samples are not lost with this process's shared memory.
pub(super) fn finish_outputs(
    ctx: &Context,
    (sequence, time_ns): (u64, u64),
    timeout: Duration,
) -> Result<()> {
    for output in ctx.connected() {
        let readers = output.subscriber_count();
        drain_acks(output);
        output.send_end_of_stream(sequence, time_ns)?;
        wait_for_acks(output, readers, timeout)?;
    }
    Ok(())
}

pub(super) fn drain_acks(output: &dyn OutputPort) -> u64 {
    crate::ports::drain_notifications(output.consumed_listener())
}

/// How often a stage polls its ports even when no wake-up arrived (a lost iceoryx2 wake-up,
/// see `ports::drain_notifications`, costs at most this).
pub(super) const SAFETY_TICK: Duration = Duration::from_millis(20);

/// Waits until `readers` acknowledgements arrived or `timeout` passed; false on timeout.
pub(super) fn wait_for_acks(
    output: &dyn OutputPort,
    readers: usize,
    timeout: Duration,
) -> Result<bool> {
    let mut acks = 0u64;
    let deadline = Instant::now() + timeout;
    while acks < readers as u64 {
        // Every reader gone: nobody is left to acknowledge. (A feedback reader ends once it
        // has the answer to its last frame, without waiting for the end of this stream, so
        // it may leave without acknowledging it.)
        if output.subscriber_count() == 0 {
            return Ok(true);
        }
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(false);
        }
        // In slices, draining after each: a lost wake-up (see `ports::drain_notifications`)
        // must not hold the end of the stream for the whole timeout.
        acks += output
            .consumed_listener()
            .timed_wait(|_| {}, left.min(SAFETY_TICK))
            .map_err(|e| anyhow!("waiting for readers of `{}`: {e:?}", output.topic()))?;
        acks += drain_acks(output);
    }
    Ok(true)
}
