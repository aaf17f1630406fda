//! `sgloc eval` through the real pipeline on a small session: the Table 2 counterpart for both
//! methods without and with the update, the JSON contract, and the Fig. 7 plot.

mod common;

use common::REPO;
use std::path::PathBuf;
use std::process::Command;

#[test]
fn eval_reports_table2_for_both_methods_and_draws_fig7() {
    let dir = std::env::temp_dir().join(format!("sgloc-eval-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let scenario = dir.join("small.toml");
    std::fs::write(
        &scenario,
        "name = \"loc-small\"\n[[path]]\ncols = 4\ncycles = 3\n",
    )
    .unwrap();
    // The paper's Python stack in its own environment (`.ci/setup` makes it).
    let python = std::env::var("SGLOC_REF_PYTHON")
        .unwrap_or_else(|_| "/var/tmp/sgloc-venv-ref/bin/python".into());
    assert!(
        std::path::Path::new(&python).is_file(),
        "{python} missing: run .ci/setup (a venv with reference/requirements.txt)"
    );
    let (stdout, report) = common::sgloc_report(
        &[
            "eval".as_ref(),
            "--python".as_ref(),
            python.as_ref(),
            "--scenario".as_ref(),
            scenario.as_os_str(),
        ],
        &dir,
    );
    assert!(
        stdout.contains("Li et al. 2026 (Table 2)") && stdout.contains("sgloc, the paper's method"),
        "{stdout}"
    );
    assert_eq!(report["runs"], 1);
    assert_eq!(report["claws"], 12);
    assert_eq!(report["paper_table2"]["no_update"]["mean_mm"], 4.57);
    for method in ["paper", "plane"] {
        for update in ["no_update", "update"] {
            let m = &report["methods"][method][update];
            let (mean, max) = (
                m["mean_mm"].as_f64().unwrap(),
                m["max_mm"].as_f64().unwrap(),
            );
            assert!(
                mean > 0.0 && max >= mean && max < 12.5,
                "{method} {update}: {m}"
            );
            assert_eq!(m["in_true_tube"], 12, "{method} {update}: {m}");
            assert_eq!(m["wrong_unflagged"], 0);
        }
        let red = &report["methods"][method]["reduction_percent"];
        assert!(red["mean"].is_number() && red["max"].is_number(), "{red}");
    }
    // On the same frames the plane method is the more accurate one.
    assert!(
        report["methods"]["plane"]["update"]["max_mm"].as_f64()
            < report["methods"]["paper"]["update"]["max_mm"].as_f64()
    );
    // The Python reference of the paper's method agrees with sgloc's, claw by claw.
    let p = &report["python_reference"];
    assert_eq!(p["estimates"], 12, "{p}");
    assert!(p["max_abs_diff_mm"].as_f64().unwrap() <= 0.5, "{p}");
    assert!(p["ms_per_frame"].as_f64().unwrap() > 0.0);
    assert_eq!(p["in_true_tube"], 12);
    assert!(
        p["sgloc_paper_method"]["ms_per_frame"].as_f64().unwrap() > 0.0,
        "{p}"
    );
    // What one extrinsic calibration and one claw estimate cost (the paper: 50 ms and 20 ms).
    let t = &report["timing_ms"];
    for key in ["extrinsic_calibration", "claw_estimate"] {
        let ms = t[key].as_f64().unwrap_or(-1.0);
        assert!(ms > 0.0 && ms < 1000.0, "{key}: {t}");
    }
    for method in ["paper", "plane"] {
        let m = &t["by_method"][method];
        assert!(
            m["detection_per_frame"]["p50"].as_f64().unwrap() > 0.0,
            "{t}"
        );
        assert!(m["detection_per_claw"].as_f64().unwrap() > 0.0, "{t}");
        assert!(
            m["claw_estimate"]["count"].as_u64().unwrap() >= 24,
            "{method}: {t}"
        );
    }
    let png = std::fs::read(report["figure"].as_str().unwrap()).unwrap();
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    let (w, h) = (
        u32::from_be_bytes(png[16..20].try_into().unwrap()),
        u32::from_be_bytes(png[20..24].try_into().unwrap()),
    );
    assert_eq!((w, h), (1200, 700));
    let _ = std::fs::remove_dir_all(&dir);
}

/// A campaign over a family: two scenes drawn, each written as a scenario file, calibrated on
/// its own chessboard views and run through the real pipeline; the report pools them, names
/// the worst with its scenario file, and a scene that cannot be run is reported, not hidden.
#[test]
fn a_campaign_over_a_family_runs_each_drawn_scene_and_pools_them() {
    let dir = std::env::temp_dir().join(format!("sgloc-campaign-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let family = std::fs::read_to_string(format!("{REPO}/scenarios/family.toml")).unwrap();
    // The committed family, small: 1920x1080 only, two or three cycles, no JPEG, every sheet
    // a tube map (each line must be in the family, or the copy is not small).
    let mut small = family.clone();
    for (from, to) in [
        (
            "resolutions = [[1920, 1080], [2560, 1440], [3840, 2160]]",
            "resolutions = [[1920, 1080]]",
        ),
        ("cycles = [8, 16]", "cycles = [2, 3]"),
        ("jpeg_share = 0.33", "jpeg_share = 0.0"),
        ("map_share = 0.5", "map_share = 1.0"),
        ("name = \"family\"", "name = \"small\""),
    ] {
        assert!(
            small.contains(from),
            "scenarios/family.toml has no `{from}`"
        );
        small = small.replace(from, to);
    }
    std::fs::write(dir.join("small.toml"), &small).unwrap();
    let family_file = dir.join("small.toml");
    let (stdout, report) = common::sgloc_report(
        &[
            "eval".as_ref(),
            "--scenes".as_ref(),
            "2".as_ref(),
            "--family".as_ref(),
            family_file.as_os_str(),
        ],
        &dir,
    );
    let pooled = &report["pooled"]["default"];
    assert_eq!(pooled["scenes"], 2, "{pooled}");
    assert_eq!(pooled["failed_scenes"], 0, "{report}");
    assert_eq!(pooled["wrong_unflagged"], 0, "{report}");
    let scenes = report["per_scene"].as_array().unwrap();
    let placements: u64 = scenes
        .iter()
        .map(|s| s["placements"].as_u64().unwrap())
        .sum();
    assert_eq!(pooled["placements"].as_u64().unwrap(), placements);
    assert!(placements >= 2 * 2 * 4 - 4, "{report}");
    for s in scenes {
        // Each scene is a scenario file of its own that the simulator takes as it is.
        let path = PathBuf::from(s["scenario"].as_str().unwrap());
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(
            text.contains("width_px = 1920") && text.starts_with("# Scene "),
            "{text}"
        );
        assert!(s["claw_error_mm"]["p99"].as_f64().unwrap() < 12.5, "{s}");
        assert!(
            s["prepare_seconds"]["render"].as_f64().unwrap() > 0.0
                && s["prepare_seconds"]["calibrate"].as_f64().unwrap() > 0.0,
            "{s}"
        );
        // A played scene's renders leave the cache (the scenario file renders them again).
        let renders =
            sgloc_sim::dataset::CachedSession::new(sgloc_sim::Simulator::load(&path).unwrap()).dir;
        assert!(
            !renders.exists(),
            "{} is still in the render cache",
            renders.display()
        );
    }
    assert!(
        stdout.contains("worst scenes:") && stdout.contains("small-0000.toml"),
        "{stdout}"
    );
    // A family with an impossible range is refused, naming the file and the field.
    std::fs::write(
        dir.join("bad.toml"),
        small.replace("hfov_deg = [70.0, 95.0]", "hfov_deg = [95.0, 70.0]"),
    )
    .unwrap();
    let out = Command::new(PathBuf::from(env!("CARGO_BIN_EXE_sgloc")))
        .current_dir(REPO)
        .args(["eval", "--scenes", "1", "--family"])
        .arg(dir.join("bad.toml"))
        .arg("--out")
        .arg(dir.join("bad-runs"))
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("bad.toml") && stderr.contains("camera.hfov_deg"),
        "{stderr}"
    );
    // A disk too full for the next scene's recordings (here: a floor no disk has) stops the
    // campaign before it plays it, naming the disk and where to go on; the report is kept.
    let short = dir.join("short-runs");
    let out = Command::new(PathBuf::from(env!("CARGO_BIN_EXE_sgloc")))
        .current_dir(REPO)
        .args(["eval", "--scenes", "2", "--min-free-gb", "1e9", "--family"])
        .arg(&family_file)
        .arg("--out")
        .arg(&short)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{stderr}");
    assert!(
        stderr.contains(&short.display().to_string()) && stderr.contains("--first-scene 0"),
        "{stderr}"
    );
    let kept: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(short.join("campaign.json")).unwrap())
            .unwrap();
    assert_eq!(kept["scenes_played"], 0, "{kept}");
    assert!(
        kept["stopped"]
            .as_str()
            .unwrap()
            .contains("less than --min-free-gb"),
        "{kept}"
    );
    // SIGTERM (or Ctrl-C) while a scene plays stops the campaign there, not only that scene's
    // run: the scene cut short is not scored, the report is kept and says where to go on.
    let cut = dir.join("cut-runs");
    let mut child = Command::new(PathBuf::from(env!("CARGO_BIN_EXE_sgloc")))
        .current_dir(REPO)
        .args(["eval", "--scenes", "2", "--family"])
        .arg(&family_file)
        .arg("--out")
        .arg(&cut)
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let mut stderr = std::io::BufReader::new(child.stderr.take().unwrap());
    let mut seen = String::new();
    loop {
        let mut line = String::new();
        let n = std::io::BufRead::read_line(&mut stderr, &mut line).unwrap();
        assert!(
            n > 0,
            "the campaign ended before its first scene played:\n{seen}"
        );
        seen += &line;
        if line.contains("sgloc: run default-small-0000") {
            break;
        }
    }
    unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
    std::io::Read::read_to_string(&mut stderr, &mut seen).unwrap();
    let status = child.wait().unwrap();
    assert_eq!(status.code(), Some(2), "{seen}");
    assert!(
        seen.contains("interrupted") && seen.contains("--first-scene 0"),
        "{seen}"
    );
    let kept: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cut.join("campaign.json")).unwrap()).unwrap();
    assert_eq!(kept["scenes_played"], 0, "{kept}");
    assert!(kept["per_scene"].as_array().unwrap().is_empty(), "{kept}");
    assert!(
        kept["stopped"].as_str().unwrap().contains("during scene 0"),
        "{kept}"
    );
}

/// `sgloc install-trial`: the default session's install as operators would meet it, on its
/// install frame through the stages' cores. The sheet's tubes are the true ones, the true
/// entry is verified, and every wrong entry by one tube is refused.
#[test]
fn the_install_trial_refuses_every_wrong_entry_on_the_default_session() {
    let out = Command::new(common::exe("sgloc"))
        .current_dir(REPO)
        .args([
            "install-trial",
            "scenarios/paper.toml",
            "--config",
            "pipeline.toml",
        ])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let trial: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(trial["install_from_sheet"], "right", "{trial}");
    assert_eq!(trial["true_entry"], "verified", "{trial}");
    let tried = trial["wrong_entries_tried"].as_u64().unwrap();
    assert!(tried >= 20, "{trial}");
    assert_eq!(
        trial["wrong_entries_refused"].as_u64(),
        Some(tried),
        "{trial}"
    );
    assert_eq!(trial["accepted"], serde_json::json!([]), "{trial}");
}
