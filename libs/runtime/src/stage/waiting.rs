//! What the stage loops wait on: a WaitSet that takes SIGTERM and SIGINT, and how a loop
//! ended.

use crate::ports::Ipc;
use anyhow::{anyhow, Result};
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;

pub(super) enum Ending {
    EndOfStream,
    Signal,
}

pub(super) fn waitset() -> Result<WaitSet<Ipc>> {
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<Ipc>()
        .map_err(|e| anyhow!("cannot create WaitSet: {e:?}"))
}

pub(super) fn is_signal(result: &WaitSetRunResult) -> bool {
    match result {
        WaitSetRunResult::TerminationRequest => true,
        // Any signal interrupts the wait (a SIGCONT after a SIGSTOP, say): only SIGTERM or
        // SIGINT stop the stage. A stage that took SIGCONT for a stop ended mid-session.
        WaitSetRunResult::Interrupt => {
            iceoryx2_bb_posix::signal::SignalHandler::termination_requested()
        }
        _ => false,
    }
}
