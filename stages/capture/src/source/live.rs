//! A camera or a stream: read on, reopened after a back-off when it goes.

use super::{open_capture, Next, SourceSpec};
use anyhow::anyhow;
use anyhow::Result;
use opencv::core::Mat;
use opencv::prelude::*;
use opencv::videoio;
use std::time::{Duration, Instant};

/// The first delay before reopening a live source: a camera that comes up after the pipeline,
/// or back from a reboot, is read within a fifth of a second of being there, and attempts on
/// one still down back off to the configured delay.
const FIRST_RETRY: Duration = Duration::from_millis(100);

/// The delay before the first attempt after a live source went (or before it was opened).
fn first_retry(retry_max: Duration) -> Duration {
    FIRST_RETRY.min(retry_max)
}

/// Schedules the next attempt on a live source after a failed one, `retry` from now, and
/// doubles the delay for the attempt after it; returns this delay.
fn back_off(retry_at: &mut Instant, retry: &mut Duration, retry_max: Duration) -> Duration {
    let delay = *retry;
    *retry_at = Instant::now() + delay;
    *retry = (delay * 2).min(retry_max);
    delay
}

/// A camera or a stream: opened on its own thread, reopened after a back-off when it goes.
pub(super) struct LiveSource {
    pub(super) spec: SourceSpec,
    capture: Option<videoio::VideoCapture>,
    /// An attempt to open the source under way on its own thread (an RTSP open can block for
    /// `STREAM_OPEN_TIMEOUT_MS`, and the stage must still stop when told).
    opening: Option<std::sync::mpsc::Receiver<Result<videoio::VideoCapture>>>,
    retry_at: Instant,
    /// The delay before the next attempt, doubling from `FIRST_RETRY` up to `retry_max`.
    retry: Duration,
    retry_max: Duration,
}

impl LiveSource {
    /// `retry`: the longest delay between attempts to reopen it.
    pub(super) fn new(spec: &SourceSpec, retry: Duration) -> Self {
        Self {
            spec: spec.clone(),
            capture: None,
            opening: None,
            retry_at: Instant::now(),
            retry: first_retry(retry),
            retry_max: retry,
        }
    }

    /// The next frame, the stream's own time of it (ms), and whether it is the first since
    /// the stream was (re)opened.
    pub(super) fn read(&mut self) -> (Next, Option<f64>, bool) {
        let first_after_open = self.capture.is_none();
        if self.capture.is_none() {
            if let Err(next) = self.open() {
                return (next, None, first_after_open);
            }
        }
        let mut mat = Mat::default();
        let ok = self.capture.as_mut().map(|c| c.read(&mut mat));
        let next = match ok {
            Some(Ok(true)) if !mat.empty() => {
                let stream_ms = self
                    .capture
                    .as_ref()
                    .and_then(|c| c.get(videoio::CAP_PROP_POS_MSEC).ok());
                self.retry = first_retry(self.retry_max);
                return (Next::Frame(mat), stream_ms, first_after_open);
            }
            other => {
                // A vanished camera or dropped stream: reopen after the retry delay.
                self.capture = None;
                let delay = back_off(&mut self.retry_at, &mut self.retry, self.retry_max);
                let why = match other {
                    Some(Err(e)) => e.to_string(),
                    _ => "no frame".into(),
                };
                Next::Failed(anyhow!(
                    "{:?} lost ({why}); will retry in {delay:?}",
                    self.spec
                ))
            }
        };
        (next, None, first_after_open)
    }

    /// Starts an attempt to open the source when the retry delay is over, or takes the one
    /// under way; `Err` with what to say when there is no capture yet.
    fn open(&mut self) -> Result<(), Next> {
        let Some(attempt) = &self.opening else {
            if Instant::now() >= self.retry_at {
                let (tx, rx) = std::sync::mpsc::channel();
                let spec = self.spec.clone();
                std::thread::spawn(move || {
                    let _ = tx.send(open_capture(&spec));
                });
                self.opening = Some(rx);
            }
            return Err(Next::Waiting);
        };
        let opened = match attempt.try_recv() {
            Err(std::sync::mpsc::TryRecvError::Empty) => return Err(Next::Waiting),
            Err(std::sync::mpsc::TryRecvError::Disconnected) => {
                Err(anyhow!("opening {:?} panicked", self.spec))
            }
            Ok(opened) => opened,
        };
        self.opening = None;
        match opened {
            Ok(c) => {
                self.capture = Some(c);
                Ok(())
            }
            Err(e) => {
                let delay = back_off(&mut self.retry_at, &mut self.retry, self.retry_max);
                Err(Next::Failed(e.context(format!("will retry in {delay:?}"))))
            }
        }
    }
}
