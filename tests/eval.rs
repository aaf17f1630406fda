//! `sgloc eval` through the real pipeline on a small session: the Table 2 counterpart for both
//! methods without and with the update, the JSON contract, and the Fig. 7 plot.

use serde_json::Value;
use std::path::PathBuf;
use std::process::Command;

const REPO: &str = env!("CARGO_MANIFEST_DIR");

#[test]
fn eval_reports_table2_for_both_methods_and_draws_fig7() {
    let dir = std::env::temp_dir().join(format!("sgloc-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let scenario = dir.join("small.toml");
    std::fs::write(&scenario, "name = \"loc-small\"\n[[path]]\ncols = 4\ncycles = 3\n").unwrap();
    let json = dir.join("eval.json");
    // The paper's Python stack in its own environment (`.ci/setup` makes it).
    let python = std::env::var("SGLOC_REF_PYTHON").unwrap_or_else(|_| "/var/tmp/sgloc-venv-ref/bin/python".into());
    assert!(
        std::path::Path::new(&python).is_file(),
        "{python} missing: run .ci/setup (a venv with reference/requirements.txt)"
    );
    let out = Command::new(PathBuf::from(env!("CARGO_BIN_EXE_sgloc")))
        .current_dir(REPO)
        .args(["eval", "--python", &python, "--scenario"])
        .arg(&scenario)
        .arg("--out")
        .arg(dir.join("runs"))
        .arg("--json")
        .arg(&json)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("Li et al. 2026 (Table 2)") && stdout.contains("sgloc, the paper's method"), "{stdout}");
    let report: Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(report["runs"], 1);
    assert_eq!(report["claws"], 12);
    assert_eq!(report["paper_table2"]["no_update"]["mean_mm"], 4.57);
    for method in ["paper", "plane"] {
        for update in ["no_update", "update"] {
            let m = &report["methods"][method][update];
            let (mean, max) = (m["mean_mm"].as_f64().unwrap(), m["max_mm"].as_f64().unwrap());
            assert!(mean > 0.0 && max >= mean && max < 12.5, "{method} {update}: {m}");
            assert_eq!(m["in_true_tube"], 12, "{method} {update}: {m}");
            assert_eq!(m["wrong_unflagged"], 0);
        }
        let red = &report["methods"][method]["reduction_percent"];
        assert!(red["mean"].is_number() && red["max"].is_number(), "{red}");
    }
    // On the same frames the plane method is the more accurate one.
    assert!(report["methods"]["plane"]["update"]["max_mm"].as_f64() < report["methods"]["paper"]["update"]["max_mm"].as_f64());
    // The Python reference of the paper's method agrees with sgloc's, claw by claw.
    let p = &report["python_reference"];
    assert_eq!(p["estimates"], 12, "{p}");
    assert!(p["max_abs_diff_mm"].as_f64().unwrap() <= 0.5, "{p}");
    assert!(p["ms_per_frame"].as_f64().unwrap() > 0.0);
    assert_eq!(p["in_true_tube"], 12);
    assert!(p["sgloc_paper_method"]["ms_per_frame"].as_f64().unwrap() > 0.0, "{p}");
    // What one extrinsic calibration and one claw estimate cost (the paper: 50 ms and 20 ms).
    let t = &report["timing_ms"];
    for key in ["extrinsic_calibration", "claw_estimate"] {
        let ms = t[key].as_f64().unwrap_or(-1.0);
        assert!(ms > 0.0 && ms < 1000.0, "{key}: {t}");
    }
    for method in ["paper", "plane"] {
        let m = &t["by_method"][method];
        assert!(m["detection_per_frame"]["p50"].as_f64().unwrap() > 0.0, "{t}");
        assert!(m["detection_per_claw"].as_f64().unwrap() > 0.0, "{t}");
        assert!(m["claw_estimate"]["count"].as_u64().unwrap() >= 24, "{method}: {t}");
    }
    let png = std::fs::read(report["figure"].as_str().unwrap()).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let (w, h) = (u32::from_be_bytes(png[16..20].try_into().unwrap()), u32::from_be_bytes(png[20..24].try_into().unwrap()));
    assert_eq!((w, h), (1200, 700));
    let _ = std::fs::remove_dir_all(&dir);
}
