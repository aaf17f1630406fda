//! The simulator's camera: the plant's capture stage (`sgloc_capture::Capture`) with a `sim:`
//! source, which plays a rendered session (from the render cache, rendering what is missing)
//! on the simulated world's clock and publishes each frame's truth on the `truth` output.
//!
//! It lives with the simulator so that the plant's `sgloc-capture` links no simulator: the
//! frame path (pacing, the shared-memory frame, the cursor, the image log) is the same code.

use anyhow::{Context as _, Result};
use sgloc_capture::source::{OpenSession, Session};
use sgloc_capture::{Capture, CaptureOutputs, Simulation, FRAMES, TRUTH};
use sgloc_msgs::GroundTruth;
use sgloc_runtime::stage_api::{FrameSender, PortSpec, Sender};
use sgloc_sim::dataset::CachedSession;
use std::path::Path;

/// A scenario's session, rendered or read from the render cache.
struct RenderedSession {
    cached: CachedSession,
}

impl Session for RenderedSession {
    fn name(&self) -> &str {
        &self.cached.sim.scenario().name
    }

    fn frame_count(&self) -> u32 {
        self.cached.sim.frame_count()
    }

    fn frame_interval_ns(&self) -> u64 {
        self.cached.sim.scenario().gait.frame_interval_ms * 1_000_000
    }

    fn frame_size_px(&self) -> (u32, u32) {
        let c = &self.cached.sim.scenario().camera;
        (c.width_px, c.height_px)
    }

    fn frame(&mut self, index: u32) -> Result<(Vec<u8>, GroundTruth, bool)> {
        let (encoded, truth, fresh) = self.cached.frame_image(index)?;
        // Sequence and capture time are the capture's to set as the frame goes out.
        Ok((encoded, truth.to_message(0, 0), fresh))
    }

    fn render_missing(&mut self) -> Result<u32> {
        self.cached.render_missing(&mut |_| {})
    }
}

fn open(scenario: &Path) -> Result<Box<dyn Session>> {
    let sim = sgloc_sim::Simulator::load(scenario)?;
    Ok(Box::new(RenderedSession {
        cached: CachedSession::new(sim),
    }))
}

sgloc_runtime::outputs! {
    /// The simulated camera's frames, and the truth beside them for a scoring sink.
    pub struct FramesAndTruth {
        frames(FRAMES): FrameSender,
        truth(TRUTH): Option<Sender<GroundTruth>>,
    }
}

impl CaptureOutputs for FramesAndTruth {
    fn frames(&self) -> &FrameSender {
        &self.frames
    }
    fn truth(&self) -> Option<&Sender<GroundTruth>> {
        self.truth.as_ref()
    }
}

/// The simulator as a capture's `sim:` source.
pub struct Simulated;

impl Simulation for Simulated {
    const OUTPUTS: &'static [PortSpec] = &[FRAMES.spec(), TRUTH.spec().optional()];
    type Outputs = FramesAndTruth;
    const SESSIONS: Option<OpenSession> = Some(open);

    fn check(scenario: &Path) -> Result<()> {
        let parsed = sgloc_sim::scenario::Scenario::load(scenario)?;
        sgloc_sim::plan::Session::plan(&parsed).with_context(|| scenario.display().to_string())?;
        Ok(())
    }
}

/// The stage `sgloc-sim-camera` runs.
pub type SimCamera = Capture<Simulated>;
