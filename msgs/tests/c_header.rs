//! The committed C header must match what cbindgen generates from `src/lib.rs`.
//! Regenerate with `SGLOC_BLESS=1 cargo test -p sgloc-msgs --test c_header`.

use std::path::Path;

#[test]
fn c_header_is_fresh() {
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let config = cbindgen::Config::from_file(crate_dir.join("cbindgen.toml"))
        .expect("msgs/cbindgen.toml is readable");
    let mut generated = Vec::new();
    cbindgen::Builder::new()
        .with_config(config)
        .with_src(crate_dir.join("src/lib.rs"))
        .generate()
        .expect("cbindgen parses msgs/src/lib.rs")
        .write(&mut generated);
    let generated = String::from_utf8(generated).unwrap();
    let header_path = crate_dir.join("include/sgloc_msgs.h");
    if std::env::var_os("SGLOC_BLESS").is_some() {
        std::fs::write(&header_path, &generated).unwrap();
        return;
    }
    let committed = std::fs::read_to_string(&header_path).unwrap_or_default();
    assert!(
        committed == generated,
        "{} is stale: run `SGLOC_BLESS=1 cargo test -p sgloc-msgs --test c_header` and commit it",
        header_path.display()
    );
}

/// A C compiler sees the same sizes and offsets as Rust.
#[test]
fn c_layout_matches_rust() {
    use sgloc_msgs::{
        FrameHeader, GaitEvent, GroundTruth, JointState, MarkerDetection, MarkerDetections,
        TruthMarker,
    };
    use std::mem::{offset_of, size_of};
    let crate_dir = Path::new(env!("CARGO_MANIFEST_DIR"));
    let dir = std::env::temp_dir().join(format!("sgloc-msgs-c-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let src = dir.join("layout.c");
    std::fs::write(
        &src,
        r#"#include <stdio.h>
#include "sgloc_msgs.h"
int main(void) {
  printf("%zu %zu %zu %zu %zu %zu %d\n", sizeof(SglocFrameHeader), offsetof(SglocFrameHeader, flags),
         sizeof(SglocMarkerDetection), offsetof(SglocMarkerDetection, corners_px),
         sizeof(SglocMarkerDetections), offsetof(SglocMarkerDetections, markers), SGLOC_MAX_MARKERS);
  printf("%zu %zu %zu %zu %zu\n", sizeof(SglocJointState), offsetof(SglocJointState, leg_joints_rad),
         offsetof(SglocJointState, arm_joints_rad), sizeof(SglocGaitEvent), offsetof(SglocGaitEvent, commanded_body_step_mm));
  printf("%zu %zu %zu %zu %zu %d\n", sizeof(SglocGroundTruth), offsetof(SglocGroundTruth, claws),
         offsetof(SglocGroundTruth, markers), offsetof(SglocGroundTruth, arm_joints_rad), sizeof(SglocTruthMarker),
         (int)SGLOC_ENCODER_COUNTS_PER_TURN);
  return 0;
}
"#,
    )
    .unwrap();
    let exe = dir.join("layout");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let status = std::process::Command::new(&cc)
        .arg("-std=c11")
        .arg("-I")
        .arg(crate_dir.join("include"))
        .arg(&src)
        .arg("-o")
        .arg(&exe)
        .status()
        .expect("a C compiler (cc) is installed");
    assert!(status.success(), "the header does not compile");
    let out = std::process::Command::new(&exe).output().unwrap();
    let expected = format!(
        "{} {} {} {} {} {} {}\n{} {} {} {} {}\n{} {} {} {} {} {}\n",
        size_of::<FrameHeader>(),
        offset_of!(FrameHeader, flags),
        size_of::<MarkerDetection>(),
        offset_of!(MarkerDetection, corners_px),
        size_of::<MarkerDetections>(),
        offset_of!(MarkerDetections, markers),
        sgloc_msgs::MAX_MARKERS,
        size_of::<JointState>(),
        offset_of!(JointState, leg_joints_rad),
        offset_of!(JointState, arm_joints_rad),
        size_of::<GaitEvent>(),
        offset_of!(GaitEvent, commanded_body_step_mm),
        size_of::<GroundTruth>(),
        offset_of!(GroundTruth, claws),
        offset_of!(GroundTruth, markers),
        offset_of!(GroundTruth, arm_joints_rad),
        size_of::<TruthMarker>(),
        sgloc_msgs::ENCODER_COUNTS_PER_TURN,
    );
    assert_eq!(String::from_utf8_lossy(&out.stdout), expected);
}
