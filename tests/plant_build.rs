//! A plant build contains no simulator: the plant's stages do not depend on it, so a build of
//! them alone does not compile the renderer, the scenarios or the truth.

use std::process::Command;

const PLANT_STAGES: &[&str] = &[
    "sgloc-capture",
    "sgloc-detect",
    "sgloc-sheet",
    "sgloc-extrinsics",
    "sgloc-snap",
    "sgloc-fuse",
];
/// The simulator's crates (`sim/`).
const SIMULATOR: &[&str] = &[
    "sgloc-sim",
    "sgloc-sim-camera",
    "sgloc-robot-sim",
    "sgloc-score",
];

#[test]
fn the_plant_stages_do_not_depend_on_the_simulator() {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    for stage in PLANT_STAGES {
        let out = Command::new(&cargo)
            .args([
                "tree",
                "--offline",
                "--prefix",
                "none",
                "--format",
                "{p}",
                "-p",
                stage,
            ])
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .output()
            .expect("cargo tree");
        let tree = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "cargo tree -p {stage}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert!(
            tree.lines().any(|l| l.starts_with(&format!("{stage} "))),
            "{stage} not in its own tree:\n{tree}"
        );
        for sim in SIMULATOR {
            assert!(
                !tree.lines().any(|l| l.starts_with(&format!("{sim} "))),
                "{stage} depends on {sim}:\n{tree}"
            );
        }
    }
}
