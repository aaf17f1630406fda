//! A malformed message never kills a stage: this test plays the capture side itself, sending
//! the real `sgloc-detect` process good frames, frames with bad headers, and end-of-stream,
//! and reads the detections back over iceoryx2 like any other robot process would.

use opencv::imgcodecs;
use opencv::prelude::*;
use sgloc_msgs::{FrameHeader, MarkerDetections, PixelFormat};
use sgloc_runtime::ports::{
    create_node, run_config, FrameOutput, InputPort, MessageInput, OutputPort,
};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const REPO: &str = env!("CARGO_MANIFEST_DIR");

#[test]
fn detect_skips_bad_frames_and_keeps_going() {
    let dir = std::env::temp_dir().join(format!("sgloc-it-badframes-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let config = dir.join("pipeline.toml");
    // The capture stage is declared for the graph but this test publishes in its place.
    std::fs::write(
        &config,
        format!(
            r#"
[run]
upstream_timeout_ms = 2000
[stages.capture]
exe = "sgloc-capture"
outputs = {{ frames = "bad/frames" }}
params = {{ source = "dir:{REPO}/tests/data/aruco" }}
[stages.detect]
exe = "sgloc-detect"
inputs = {{ frames = "bad/frames" }}
outputs = {{ detections = "bad/detections" }}
[stages.detect.params]
robot_marker_ids = [40, 98, 62, 23]
[stages.detect.params.aruco]
dictionary = "DICT_6X6_250"
"#
        ),
    )
    .unwrap();
    let run_id = format!("badframes-{}", std::process::id());
    // The run's shared memory goes when the test ends, pass or fail (dropped after the node).
    struct RemoveRunFiles(String);
    impl Drop for RemoveRunFiles {
        fn drop(&mut self) {
            let _ = sgloc_runtime::shm::remove_run_files(&self.0);
        }
    }
    let _clean = RemoveRunFiles(run_id.clone());
    let node = create_node("test-capture", &run_config(&run_id).unwrap()).unwrap();
    let frames = FrameOutput::open(&node, "bad/frames", 640 * 480, 1).unwrap();
    let detections =
        MessageInput::<MarkerDetections>::open(&node, "detections", "bad/detections").unwrap();

    let detect =
        std::path::PathBuf::from(env!("CARGO_BIN_EXE_sgloc")).with_file_name("sgloc-detect");
    let mut child = Command::new(detect)
        .args([
            "--config",
            config.to_str().unwrap(),
            "--stage",
            "detect",
            "--run-id",
            &run_id,
        ])
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let start = Instant::now();
    while frames.subscriber_count() == 0 {
        assert!(
            start.elapsed() < Duration::from_secs(20),
            "detect never subscribed"
        );
        std::thread::sleep(Duration::from_millis(20));
    }

    let image = imgcodecs::imread(
        format!("{REPO}/tests/data/aruco/singlemarkersoriginal.jpg").as_str(),
        imgcodecs::IMREAD_GRAYSCALE,
    )
    .unwrap();
    let pixels = image.data_bytes().unwrap();
    let good = |sequence| FrameHeader {
        sequence,
        capture_time_ns: 1_000 + sequence,
        published_ns: 0,
        width_px: 640,
        height_px: 480,
        stride_bytes: 640,
        pixel_format: PixelFormat::Gray8 as u32,
        camera_id: 0,
        flags: 0,
    };
    let send = |header: FrameHeader, len: usize| {
        frames
            .send_frame(header, len, |out| {
                for (o, p) in out.iter_mut().zip(pixels) {
                    o.write(*p);
                }
                Ok(())
            })
            .unwrap();
        std::thread::sleep(Duration::from_millis(100));
    };
    send(good(0), pixels.len());
    send(
        FrameHeader {
            pixel_format: 99,
            ..good(1)
        },
        pixels.len(),
    ); // unknown pixel format
    send(
        FrameHeader {
            height_px: 960,
            ..good(2)
        },
        pixels.len(),
    ); // header larger than payload
    send(good(3), pixels.len());
    frames.send_end_of_stream(3, 1_003).unwrap();

    let mut got = Vec::new();
    let mut ended = false;
    let take = |got: &mut Vec<(u64, u64, u32, u32)>, ended: &mut bool| {
        detections
            .receive_each(&mut |sample| {
                let d = sample.unwrap().message::<MarkerDetections>().unwrap();
                if d.flags & sgloc_msgs::FRAME_FLAG_END_OF_STREAM != 0 {
                    *ended = true;
                } else {
                    got.push((
                        d.sequence,
                        d.capture_time_ns,
                        d.marker_count,
                        d.foreign_marker_count,
                    ));
                }
            })
            .unwrap();
    };
    let status = loop {
        take(&mut got, &mut ended);
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "detect did not finish"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    take(&mut got, &mut ended);
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert!(status.success(), "detect died: {stderr}");
    assert!(
        stderr.contains("frame 1: skipped") && stderr.contains("unknown pixel format"),
        "{stderr}"
    );
    assert!(stderr.contains("frame 2: payload"), "{stderr}");
    // Four robot ids configured, two of the photo's six are foreign; the bad frames are gone.
    assert_eq!(got, vec![(0, 1_000, 4, 2), (3, 1_003, 4, 2)]);
    assert!(ended, "end of stream was passed on");
}
