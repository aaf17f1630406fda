//! Fuzzed messages through real processes: each stage that reads messages (detect,
//! extrinsics, snap, fuse, score) is started as its own process, and this test plays every
//! one of its inputs over iceoryx2, as a foreign robot process would: a simulated session's
//! messages, most of them damaged (NaN, infinite and huge numbers, counts over capacity,
//! unknown ids and claws, random flags; frames with headers that do not fit their payload),
//! sent with repeated, rewound, skipped and duplicated sequence numbers. Then a few sound
//! frames and the end of the stream. The stage must neither panic nor hang: it ends cleanly
//! on the end of the stream, logs what it skipped, and still handles the sound frames after
//! the damage (its outputs carry them; score writes its summary).
//!
//! Seeded: `SGLOC_FUZZ_SEED` (default 2026); `SGLOC_FUZZ_FRAMES` (default 150) frames of
//! damage per stage, each frame one message on every input. The number of messages sent is
//! printed per stage. A message of another layout under a message's type name cannot even
//! connect (`a_message_of_another_layout_cannot_connect`).

mod common;
use common::{env_u64, exe, scratch, Rng};

use iceoryx2::prelude::ZeroCopySend;
use sgloc_msgs::{
    CameraExtrinsics, ClawEstimates, ClawObservation, FrameHeader, GaitEvent, GroundTruth,
    InstallEntry, MarkerDetection, MarkerDetections, Message, PixelFormat, RobotPose,
    SheetRegistration, SheetState, SnappedClaw, SnappedClaws, MAX_CLAWS, MAX_MARKERS,
};
use sgloc_runtime::ports::{
    create_node, run_config, FrameOutput, InputPort, MessageInput, MessageOutput, OutputPort,
};
use sgloc_runtime::PipelineConfig;
use sgloc_sim::plan::Session;
use sgloc_sim::Simulator;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const SESSION: &str =
    "name = \"message-fuzz\"\n[gait]\nsettled_frames = 3\n[[path]]\ncols = 4\ncycles = 2\n";
const WIDTH: u32 = 640;
const HEIGHT: u32 = 480;

/// Overwrites one to four aligned words of `value` with what a damaged or hostile sender
/// could put there. Every message is `#[repr(C)]` of integers and floats only, so any bytes
/// are a value of it (which is what a reader over shared memory must assume, too).
fn damage<M: Message + Copy>(rng: &mut Rng, value: &M) -> M {
    let mut out = *value;
    let size = std::mem::size_of::<M>();
    // Safety: `M` is plain old data (see above); the slice covers exactly `out`.
    let bytes = unsafe { std::slice::from_raw_parts_mut((&mut out as *mut M).cast::<u8>(), size) };
    for _ in 0..1 + rng.below(4) {
        if rng.chance(50) && size >= 8 {
            let at = rng.below((size / 8) as u64) as usize * 8;
            let word: f64 = match rng.below(8) {
                0 => f64::NAN,
                1 => f64::INFINITY,
                2 => f64::NEG_INFINITY,
                3 => 1e300,
                4 => -1e300,
                5 => f64::from_bits(rng.next()),
                6 => 0.0,
                _ => (rng.below(200_000) as f64 - 100_000.0) / 7.0,
            };
            bytes[at..at + 8].copy_from_slice(&word.to_ne_bytes());
        } else {
            let at = rng.below((size / 4) as u64) as usize * 4;
            let word: u32 = match rng.below(7) {
                0 => u32::MAX,
                1 => i32::MIN as u32,
                2 => rng.below(8) as u32,
                3 => rng.below(300) as u32,
                4 => (MAX_MARKERS as u32) + rng.below(3) as u32,
                5 => 0,
                _ => rng.next() as u32,
            };
            bytes[at..at + 4].copy_from_slice(&word.to_ne_bytes());
        }
    }
    out
}

/// One input of the stage under test, as this test publishes it.
enum Publisher {
    Frames(Box<FrameOutput>),
    Message(Box<dyn FuzzOutput>),
}

/// A message input: its session of sound messages by frame, and a publisher.
trait FuzzOutput {
    fn port(&self) -> &dyn OutputPort;
    /// Sends frame `index`'s message as `sequence`, damaged if `damaged`; false if the frame
    /// has no message on this input.
    fn send(&self, rng: &mut Rng, index: usize, sequence: u64, damaged: bool) -> bool;
}

struct Typed<M: Message + Copy> {
    output: MessageOutput<M>,
    /// Per frame of the session, the messages of it (gait events: none or several).
    session: Vec<Vec<M>>,
}

fn with_sequence<M: Message + Copy>(m: &M, sequence: u64) -> M {
    let mut out = *m;
    // Every message leads with its frame's sequence number (see `sgloc_msgs`).
    // Safety: as in `damage`; the first field of every message is `sequence: u64`.
    unsafe { *(&mut out as *mut M).cast::<u64>() = sequence };
    debug_assert_eq!(out.sequence(), sequence);
    out
}

impl<M: Message + Copy> FuzzOutput for Typed<M> {
    fn port(&self) -> &dyn OutputPort {
        &self.output
    }
    fn send(&self, rng: &mut Rng, index: usize, sequence: u64, damaged: bool) -> bool {
        let Some(messages) = self.session.get(index % self.session.len().max(1)) else {
            return false;
        };
        let mut sent = false;
        for m in messages {
            let mut value = with_sequence(m, sequence);
            if damaged {
                // End of stream is how a stream ends, not damage: drawn again if hit.
                value = loop {
                    let v = damage(rng, &value);
                    if !v.is_end_of_stream() {
                        break v;
                    }
                };
            }
            self.output.send(&value).unwrap();
            sent = true;
        }
        sent
    }
}

/// The session's sound messages, per frame, from the simulator (the test's own inputs; the
/// stage under test sees only what is published to it).
struct Sound {
    truth: Vec<GroundTruth>,
    detections: Vec<MarkerDetections>,
    joints: Vec<sgloc_msgs::JointState>,
    gait: Vec<Vec<GaitEvent>>,
    estimates: Vec<ClawEstimates>,
    snapped: Vec<SnappedClaws>,
    poses: Vec<RobotPose>,
    extrinsics: Vec<CameraExtrinsics>,
}

fn sound(scenario: &Path) -> Sound {
    let sim = Simulator::load(scenario).unwrap();
    let session = Session::plan(sim.scenario()).unwrap();
    let mut s = Sound {
        truth: vec![],
        detections: vec![],
        joints: vec![],
        gait: vec![],
        estimates: vec![],
        snapped: vec![],
        poses: vec![],
        extrinsics: vec![],
    };
    let mut published = 0u32;
    for index in 0..sim.frame_count() {
        let t = sim.truth(index).unwrap();
        let (seq, time) = (index as u64, 1_000_000 + index as u64 * 33_000_000);
        s.truth.push(t.to_message(seq, time));
        let mut d = MarkerDetections {
            sequence: seq,
            capture_time_ns: time,
            ..Default::default()
        };
        for m in t.markers.iter().filter(|m| m.visible).take(MAX_MARKERS) {
            d.markers[d.marker_count as usize] = MarkerDetection {
                marker_id: m.id,
                reserved: 0,
                corners_px: m.corners_px,
            };
            d.marker_count += 1;
        }
        s.detections.push(d);
        let f = &session.frames[index as usize];
        // The controller's messages on its own clock (here the frames' own), its events half a
        // frame before the frame that shows them.
        let events: Vec<GaitEvent> = session
            .events
            .iter()
            .filter(|e| e.frame == index)
            .map(|e| {
                let mut g = sgloc_robot_sim::gait_event(e);
                g.controller_time_ns = time.saturating_sub(16_000_000);
                g
            })
            .collect();
        published += events.len() as u32;
        let anchored: Vec<bool> = f.claws.iter().map(|c| c.anchored).collect();
        let mut j = sgloc_robot_sim::joint_state(f, f, 0.0, &anchored);
        j.controller_time_ns = time;
        j.gait_events_published = published;
        s.joints.push(j);
        s.gait.push(events);
        let mut e = ClawEstimates {
            sequence: seq,
            capture_time_ns: time,
            cycle: t.cycle,
            ..Default::default()
        };
        let mut sn = SnappedClaws {
            sequence: seq,
            capture_time_ns: time,
            cycle: t.cycle,
            ..Default::default()
        };
        for c in t.claws.iter().take(MAX_CLAWS) {
            let k = e.claw_count as usize;
            e.claws[k] = ClawObservation {
                claw: c.claw,
                marker_id: c.marker_id,
                position_mm: [c.x_mm, c.y_mm],
                ..Default::default()
            };
            e.claw_count += 1;
            sn.claws[k] = SnappedClaw {
                claw: c.claw,
                tube_row: c.tube[0],
                tube_col: c.tube[1],
                measured_mm: [c.x_mm, c.y_mm],
                snapped_mm: [c.x_mm, c.y_mm],
                sigma_mm: 0.5,
                margin_mm: 10.0,
                ..Default::default()
            };
            sn.claw_count += 1;
        }
        s.estimates.push(e);
        s.snapped.push(sn);
        s.poses.push(RobotPose {
            sequence: seq,
            capture_time_ns: time,
            cycle: t.cycle,
            body_x_mm: t.body.x_mm,
            body_y_mm: t.body.y_mm,
            body_heading_rad: t.body.heading_rad,
            ..Default::default()
        });
        s.extrinsics.push(CameraExtrinsics {
            sequence: seq,
            capture_time_ns: time,
            version: 1,
            points_used: 16,
            camera_rvec: t.camera_from_world.rvec,
            camera_tvec_mm: t.camera_from_world.tvec,
            ..Default::default()
        });
    }
    s
}

/// The repository's pipeline.toml on the fuzz session, with short timeouts (the test's inputs
/// end together; a stage's readers that are not there are not waited for long).
fn pipeline(dir: &Path) -> PathBuf {
    let scenario = dir.join("scenario.toml");
    std::fs::write(&scenario, SESSION).unwrap();
    // The controller's clock is the frames' (offset 0), so the readings cover the frames.
    // The sheet stage reads the fuzzed frames through a camera of their size.
    let camera = dir.join("camera-640x480.yml");
    let model = sgloc_geometry::CameraModel::new(
        500.0,
        500.0,
        319.5,
        239.5,
        sgloc_geometry::Distortion::default(),
        WIDTH,
        HEIGHT,
    );
    std::fs::write(&camera, model.to_opencv_yaml(&[])).unwrap();
    let controller = "controller = { clock_offset_ms = 0.0, max_wait_ms = 100.0 }";
    common::repo_pipeline(
        dir,
        "pipeline.toml",
        &scenario,
        &format!(
            "[run]\nupstream_timeout_ms = 1000\nsegment_minutes = 0\n[stages.extrinsics.params]\n{controller}\n[stages.fuse.params]\n{controller}\n[stages.sheet.params]\ncamera = \"{}\"\nmax_rate_hz = 0.0",
            camera.display()
        ),
    )
}

struct RemoveRunFiles(String);

impl Drop for RemoveRunFiles {
    fn drop(&mut self) {
        let _ = sgloc_runtime::shm::remove_run_files(&self.0);
    }
}

/// The stage's first output, read back: which sequences it carried.
struct Tap(Box<dyn InputPort>);

impl Tap {
    fn take(&self, seen: &mut Vec<u64>) {
        self.0
            .receive_each(&mut |s| {
                if let Ok(s) = s {
                    if !s.end_of_stream {
                        seen.push(s.sequence);
                    }
                }
            })
            .unwrap();
    }
}

fn wait_exit(
    child: &mut Child,
    limit: Duration,
    tap: Option<&Tap>,
    seen: &mut Vec<u64>,
) -> std::process::ExitStatus {
    let started = Instant::now();
    loop {
        if let Some(t) = tap {
            t.take(seen);
        }
        if let Some(status) = child.try_wait().unwrap() {
            if let Some(t) = tap {
                t.take(seen);
            }
            return status;
        }
        if started.elapsed() > limit {
            let _ = child.kill();
            panic!("the stage did not end within {limit:?} of its end of stream (a hang)");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Fuzzes `stage` through its process; returns the messages sent.
fn fuzz_stage(stage: &str) -> u64 {
    let frames = env_u64("SGLOC_FUZZ_FRAMES", 150);
    let mut rng = Rng::for_test(env_u64("SGLOC_FUZZ_SEED", 2026), stage);
    let dir = scratch("msgfuzz", stage);
    let config_path = pipeline(&dir);
    let config = PipelineConfig::load(&config_path).unwrap();
    let sound = sound(&dir.join("scenario.toml"));
    let run_id = format!("msgfuzz-{stage}-{}", std::process::id());
    let _clean = RemoveRunFiles(run_id.clone());
    let node = create_node("test-fuzzer", &run_config(&run_id).unwrap()).unwrap();

    let section = &config.stages[stage];
    let mut inputs: Vec<(String, Publisher)> = Vec::new();
    for (port, topic) in &section.inputs {
        let publisher = match port.as_str() {
            "frames" => Publisher::Frames(Box::new(
                FrameOutput::open(
                    &node,
                    topic,
                    (WIDTH * HEIGHT) as usize,
                    config.consumers_of(topic),
                )
                .unwrap(),
            )),
            "detections" => Publisher::Message(Box::new(Typed {
                output: MessageOutput::open(&node, topic).unwrap(),
                session: sound.detections.iter().map(|m| vec![*m]).collect(),
            })),
            "joint_state" => Publisher::Message(Box::new(Typed {
                output: MessageOutput::open(&node, topic).unwrap(),
                session: sound.joints.iter().map(|m| vec![*m]).collect(),
            })),
            "gait_events" => Publisher::Message(Box::new(Typed {
                output: MessageOutput::open(&node, topic).unwrap(),
                session: sound.gait.clone(),
            })),
            "snapped" => Publisher::Message(Box::new(Typed {
                output: MessageOutput::open(&node, topic).unwrap(),
                session: sound.snapped.iter().map(|m| vec![*m]).collect(),
            })),
            "claw_estimates" => Publisher::Message(Box::new(Typed {
                output: MessageOutput::open(&node, topic).unwrap(),
                session: sound.estimates.iter().map(|m| vec![*m]).collect(),
            })),
            "truth" => Publisher::Message(Box::new(Typed {
                output: MessageOutput::open(&node, topic).unwrap(),
                session: sound.truth.iter().map(|m| vec![*m]).collect(),
            })),
            "robot_pose" => Publisher::Message(Box::new(Typed {
                output: MessageOutput::open(&node, topic).unwrap(),
                session: sound.poses.iter().map(|m| vec![*m]).collect(),
            })),
            "extrinsics" => Publisher::Message(Box::new(Typed {
                output: MessageOutput::open(&node, topic).unwrap(),
                session: sound.extrinsics.iter().map(|m| vec![*m]).collect(),
            })),
            // An operator's install entry now and then (not per frame).
            "install" => Publisher::Message(Box::new(Typed::<InstallEntry> {
                output: MessageOutput::open(&node, topic).unwrap(),
                session: (0..sound.truth.len())
                    .map(|i| {
                        if i % 20 == 7 {
                            vec![InstallEntry::default()]
                        } else {
                            vec![]
                        }
                    })
                    .collect(),
            })),
            // The sheet's registration of a few frames, at the truth's camera.
            "sheet" => Publisher::Message(Box::new(Typed::<SheetRegistration> {
                output: MessageOutput::open(&node, topic).unwrap(),
                session: sound
                    .truth
                    .iter()
                    .enumerate()
                    .map(|(i, t)| {
                        let r = SheetRegistration {
                            sequence: t.sequence,
                            capture_time_ns: t.capture_time_ns,
                            state: SheetState::Absolute as u32,
                            camera_rvec: t.camera_rvec,
                            camera_tvec_mm: t.camera_tvec_mm,
                            ..Default::default()
                        };
                        if i % 5 == 0 {
                            vec![r]
                        } else {
                            vec![]
                        }
                    })
                    .collect(),
            })),
            other => panic!("no fuzzer for input `{other}` of `{stage}`"),
        };
        inputs.push((port.clone(), publisher));
    }
    // The stage's per-frame output, read back as any robot process would.
    let topic = |port: &str| section.outputs[port].clone();
    let tap: Option<Tap> = match stage {
        "detect" => Some(Tap(Box::new(
            MessageInput::<MarkerDetections>::open(&node, "tap", &topic("detections")).unwrap(),
        ))),
        "extrinsics" => Some(Tap(Box::new(
            MessageInput::<ClawEstimates>::open(&node, "tap", &topic("claw_estimates")).unwrap(),
        ))),
        "snap" => Some(Tap(Box::new(
            MessageInput::<SnappedClaws>::open(&node, "tap", &topic("snapped")).unwrap(),
        ))),
        "fuse" => Some(Tap(Box::new(
            MessageInput::<RobotPose>::open(&node, "tap", &topic("robot_pose")).unwrap(),
        ))),
        "sheet" => Some(Tap(Box::new(
            MessageInput::<SheetRegistration>::open(&node, "tap", &topic("sheet")).unwrap(),
        ))),
        _ => None,
    };

    let mut child = Command::new(exe(&section.exe))
        .args([
            "--config",
            config_path.to_str().unwrap(),
            "--stage",
            stage,
            "--run-id",
            &run_id,
        ])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    // Drained as it runs (a stage logging every skip must never block on a full pipe).
    let stderr = common::drain_stderr(&mut child);
    let started = Instant::now();
    let connected = |p: &Publisher| match p {
        Publisher::Frames(f) => f.subscriber_count() > 0,
        Publisher::Message(m) => m.port().subscriber_count() > 0,
    };
    while !inputs.iter().all(|(_, p)| connected(p)) {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "`{stage}` never subscribed to all its inputs"
        );
        assert!(
            child.try_wait().unwrap().is_none(),
            "`{stage}` ended before it subscribed"
        );
        std::thread::sleep(Duration::from_millis(10));
    }

    let pixels = vec![128u8; (WIDTH * HEIGHT) as usize];
    let sound_header = |sequence: u64| FrameHeader {
        sequence,
        capture_time_ns: 1_000_000 + sequence * 33_000_000,
        published_ns: 0,
        width_px: WIDTH,
        height_px: HEIGHT,
        stride_bytes: WIDTH,
        pixel_format: PixelFormat::Gray8 as u32,
        camera_id: 0,
        flags: 0,
    };
    let send_frame = |f: &FrameOutput, rng: &mut Rng, sequence: u64, damaged: bool| {
        let (header, len) = if damaged {
            let mut h = damage(rng, &sound_header(sequence));
            h.sequence = sequence;
            h.flags &= !sgloc_msgs::FRAME_FLAG_END_OF_STREAM;
            (h, rng.below(pixels.len() as u64 + 1) as usize)
        } else {
            (sound_header(sequence), pixels.len())
        };
        f.send_frame(header, len, |out| {
            for (o, p) in out.iter_mut().zip(&pixels) {
                o.write(*p);
            }
            Ok(())
        })
        .unwrap();
    };

    let mut sent = 0u64;
    let mut sequence = 0u64;
    let mut highest = 0u64;
    let mut sequences = Vec::new();
    for index in 0..frames as usize {
        // The sequence this frame goes out as: mostly the next, else repeated, rewound or
        // jumped ahead a little.
        sequence = match rng.below(10) {
            0 => sequence,
            1 => sequence.saturating_sub(1 + rng.below(5)),
            2 => sequence + 2 + rng.below(5),
            _ => sequence + 1,
        };
        highest = highest.max(sequence);
        sequences.push(sequence);
        for (_, p) in &inputs {
            // Now and then an input skips a frame, or sends it twice.
            let copies = match rng.below(12) {
                0 => 0,
                1 => 2,
                _ => 1,
            };
            for _ in 0..copies {
                let damaged = rng.chance(70);
                match p {
                    Publisher::Frames(f) => {
                        send_frame(f, &mut rng, sequence, damaged);
                        sent += 1;
                    }
                    Publisher::Message(m) => {
                        sent += u64::from(m.send(&mut rng, index, sequence, damaged))
                    }
                }
            }
        }
        // Paced so the stage's 64-sample buffers take it all (an overflow would only drop).
        std::thread::sleep(Duration::from_millis(3));
        if let Some(status) = child.try_wait().unwrap() {
            panic!(
                "`{stage}` ended mid-fuzz ({status}) after {sent} messages:\n{}",
                stderr.join().unwrap()
            );
        }
    }
    // Then sound frames past everything sent, on every input, and the end of the stream.
    let sound_from = highest + 10;
    let sound_count = 6u64;
    for k in 0..sound_count {
        let index = (frames + k) as usize;
        for (_, p) in &inputs {
            match p {
                Publisher::Frames(f) => send_frame(f, &mut rng, sound_from + k, false),
                Publisher::Message(m) => {
                    m.send(&mut rng, index, sound_from + k, false);
                }
            }
            sent += 1;
        }
        std::thread::sleep(Duration::from_millis(30));
    }
    let last = sound_from + sound_count - 1;
    for (_, p) in &inputs {
        match p {
            Publisher::Frames(f) => f.send_end_of_stream(last, 0).unwrap(),
            Publisher::Message(m) => m.port().send_end_of_stream(last, 0).unwrap(),
        }
    }
    let mut seen = Vec::new();
    let status = wait_exit(&mut child, Duration::from_secs(60), tap.as_ref(), &mut seen);
    let stderr = stderr.join().unwrap();
    let what = format!(
        "`{stage}` fuzzed with {sent} messages (seed {})",
        env_u64("SGLOC_FUZZ_SEED", 2026)
    );
    assert!(
        !stderr.contains("panicked"),
        "{what}: it panicked:\n{stderr}"
    );
    assert!(
        status.success(),
        "{what}: it ended with {status}:\n{stderr}"
    );
    let skipped = stderr.lines().filter(|l| l.contains("skip")).count();
    eprintln!(
        "{what}: ended cleanly, {skipped} log lines of skipped input; outputs at {} sequences",
        seen.len()
    );
    // What it sent for the sound frames after the damage.
    let after: Vec<u64> = seen.iter().copied().filter(|s| *s >= sound_from).collect();
    match stage {
        "score" => {
            sgloc_score::Summary::read_run(&dir.join("recordings").join(&run_id))
                .unwrap_or_else(|e| panic!("{what}: {e:#}"));
        }
        _ => assert!(
            !after.is_empty(),
            "{what}: nothing sent for the sound frames {sound_from}..={last} after the damage (sent {seen:?}):\n{stderr}"
        ),
    }
    let _ = std::fs::remove_dir_all(&dir);
    sent
}

#[test]
fn detect_survives_damaged_frames_and_extrinsics() {
    fuzz_stage("detect");
}

#[test]
fn extrinsics_survives_damaged_messages() {
    fuzz_stage("extrinsics");
}

#[test]
fn snap_survives_damaged_messages() {
    fuzz_stage("snap");
}

#[test]
fn fuse_survives_damaged_messages() {
    fuzz_stage("fuse");
}

#[test]
fn sheet_survives_damaged_messages() {
    fuzz_stage("sheet");
}

#[test]
fn score_survives_damaged_messages() {
    fuzz_stage("score");
}

/// A sender whose `SnappedClaws` has another layout (an old build, a foreign process with its
/// own header) under the same versioned type name.
#[repr(C)]
#[derive(Debug, Clone, Copy, Default, ZeroCopySend)]
#[type_name("sgloc/SnappedClaws/v2")]
struct ShortSnappedClaws {
    sequence: u64,
    capture_time_ns: u64,
    flags: u32,
    claw_count: u32,
}

sgloc_msgs::impl_message!(
    ShortSnappedClaws,
    "snapped_claws",
    sgloc_msgs::PER_FRAME_QOS
);

#[test]
fn a_message_of_another_layout_cannot_connect() {
    let run_id = format!("msgfuzz-layout-{}", std::process::id());
    let _clean = RemoveRunFiles(run_id.clone());
    let node = create_node("test-layout", &run_config(&run_id).unwrap()).unwrap();
    let _reader = MessageInput::<SnappedClaws>::open(&node, "snapped", "fuzz/snapped").unwrap();
    let wrong = MessageOutput::<ShortSnappedClaws>::open(&node, "fuzz/snapped");
    let why = format!(
        "{:?}",
        wrong
            .err()
            .expect("a payload of another size was let onto the topic")
    );
    assert!(
        why.contains("fuzz/snapped"),
        "the refusal names the topic: {why}"
    );
    // The right layout still connects.
    MessageOutput::<SnappedClaws>::open(&node, "fuzz/snapped").unwrap();
}
