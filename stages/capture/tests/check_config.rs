//! The stage binary's `--check-config` contract (what the launcher relies on for swapped-in
//! stages): it accepts a good section and refuses a bad one naming file, stage and field.

use std::process::Command;

fn write(dir: &std::path::Path, source: &str) -> std::path::PathBuf {
    let path = dir.join("pipeline.toml");
    std::fs::write(
        &path,
        format!("[stages.cam]\nexe = \"sgloc-capture\"\noutputs = {{ frames = \"t/frames\" }}\nparams = {{ source = \"{source}\" }}\n"),
    )
    .unwrap();
    path
}

#[test]
fn check_config_accepts_and_refuses() {
    let dir = std::env::temp_dir().join(format!("sgloc-capture-check-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let images = concat!(env!("CARGO_MANIFEST_DIR"), "/../../tests/data/aruco");
    let run = |config: &std::path::Path| {
        Command::new(env!("CARGO_BIN_EXE_sgloc-capture"))
            .args([
                "--config",
                config.to_str().unwrap(),
                "--stage",
                "cam",
                "--check-config",
            ])
            .output()
            .unwrap()
    };
    let good = run(&write(&dir, &format!("dir:{images}")));
    assert!(
        good.status.success(),
        "{}",
        String::from_utf8_lossy(&good.stderr)
    );
    let bad = run(&write(&dir, "tape:/dev/st0"));
    let stderr = String::from_utf8_lossy(&bad.stderr);
    assert!(!bad.status.success());
    assert!(
        stderr.contains("pipeline.toml")
            && stderr.contains("stage `cam`")
            && stderr.contains("params.source"),
        "{stderr}"
    );
}

/// The plant's capture has no simulator: a `sim:` source is refused before start, naming the
/// stage that plays one.
#[test]
fn the_plant_capture_refuses_a_simulated_source() {
    let dir = std::env::temp_dir().join(format!("sgloc-capture-check-sim-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let scenario = concat!(env!("CARGO_MANIFEST_DIR"), "/../../scenarios/paper.toml");
    let out = Command::new(env!("CARGO_BIN_EXE_sgloc-capture"))
        .args([
            "--config",
            write(&dir, &format!("sim:{scenario}")).to_str().unwrap(),
            "--stage",
            "cam",
            "--check-config",
        ])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("params.source") && stderr.contains("sgloc-sim-camera"),
        "{stderr}"
    );
}
