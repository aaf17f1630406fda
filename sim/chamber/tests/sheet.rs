//! The sheet stage (`sgloc-sheet`) on rendered frames: the tube openings of the default scene
//! registered absolutely on the site's sheet, every matched opening in its true tube and the
//! camera where it truly is; a camera aimed into the field, with no outline, lane or plug in
//! view, registered only relatively (never absolute and wrong). The stage reads the pixels and
//! the calibrated camera; the truth is read here only to score.

use nalgebra::{Point2, Vector3};
use sgloc_geometry::registration::{tube_at, SheetGrid};
use sgloc_geometry::tubesheet::hualong_one;
use sgloc_geometry::{CameraModel, Pose, TubeSheet};
use sgloc_msgs::SheetState;
use sgloc_sheet::{SheetCore, SheetOutcome, SheetParams};
use sgloc_sim::Simulator;
use std::path::Path;

fn repo(path: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .join(path)
}

/// The sheet stage's core as `pipeline.toml` configures it.
fn core() -> SheetCore {
    let params: SheetParams = toml::from_str(
        "camera = \"scenarios/paper.camera.yml\"\ntube_inner_diameter_mm = 15.46\ntube_outer_diameter_mm = 17.48",
    )
    .unwrap();
    let camera = CameraModel::load(&repo("scenarios/paper.camera.yml")).unwrap();
    let grid = SheetGrid::new(&TubeSheet::Lattice(hualong_one())).unwrap();
    SheetCore::new(camera, grid, params)
}

fn scenario(edit: &[(&str, &str)]) -> Simulator {
    let mut text = std::fs::read_to_string(repo("scenarios/paper.toml")).unwrap();
    for (from, to) in edit {
        assert!(text.contains(from), "{from}");
        text = text.replace(from, to);
    }
    Simulator::new(&text, "paper.toml (edited)").unwrap()
}

/// Frame `index` through the core, with the truth's camera.
fn register(sim: &Simulator, core: &SheetCore, index: u32) -> (SheetOutcome, Pose, f64) {
    let (frame, truth) = sim.render(index).unwrap();
    let image = sgloc_sim::to_mat(&frame).unwrap();
    let started = std::time::Instant::now();
    let outcome = core.frame(&image).unwrap();
    let ms = started.elapsed().as_secs_f64() * 1e3;
    let c = &truth.camera_from_world;
    (
        outcome,
        Pose::from_rvec_tvec(Vector3::from(c.rvec), Vector3::from(c.tvec)),
        ms,
    )
}

/// The tube the true camera sees at a pixel (the ray through it meets the sheet within the
/// bore: seen obliquely, the dark of a bore's centre lies off its axis at the face, towards the
/// far wall).
fn true_tube(
    truth: &Pose,
    camera: &CameraModel,
    px: &Point2<f64>,
) -> Option<sgloc_geometry::TubeId> {
    let hit = sgloc_geometry::pose::pixel_on_plane(camera, truth, px, 0.0).ok()?;
    hualong_one()
        .without_exclusions()
        .snap(&Point2::new(hit.x, hit.y))
        .filter(|s| s.distance_mm < BORE_RADIUS_MM)
        .map(|s| s.tube)
}

/// Hualong One's tube bore (15.46 mm across), mm.
const BORE_RADIUS_MM: f64 = 15.46 / 2.0;

#[test]
fn the_default_scene_registers_absolutely_with_every_opening_in_its_true_tube() {
    let sim = scenario(&[]);
    let core = core();
    // The install frame, and a frame of the crawl with a leg swinging over the field.
    for index in [0, 9] {
        let (outcome, truth, ms) = register(&sim, &core, index);
        let reg = outcome
            .registration
            .as_ref()
            .unwrap_or_else(|| panic!("frame {index}: {:?}", outcome.failure));
        let fit = outcome.fit.as_ref().unwrap();
        eprintln!(
            "frame {index}: {} openings, {} on the lattice, RMS {:.3} px; {} cells without an opening, {} unexplained, runner-up {:?} (margin {}); {ms:.0} ms",
            outcome.openings_px.len(),
            fit.matched.len(),
            fit.rms_px,
            reg.informative_cells,
            reg.best.mismatches,
            reg.runner_up,
            reg.margin
        );
        eprintln!("  steps: {:?}", outcome.timings);
        assert_eq!(outcome.state, SheetState::Absolute, "frame {index}");
        assert!(
            fit.matched.len() > 3000,
            "frame {index}: {} openings matched",
            fit.matched.len()
        );
        let wrong: Vec<_> = fit
            .matched
            .iter()
            .filter(|&&(a, b, i)| {
                tube_at(core.grid(), reg, a, b).map(|t| t.0)
                    != true_tube(
                        &truth,
                        &sim.session.world.camera.model,
                        &outcome.openings_px[i],
                    )
            })
            .collect();
        for &&(a, b, i) in &wrong {
            let px = outcome.openings_px[i];
            eprintln!(
                "  ({a},{b}) at {px:?}: registered {:?}, truly {:?}",
                tube_at(core.grid(), reg, a, b),
                true_tube(&truth, &sim.session.world.camera.model, &px)
            );
        }
        assert!(
            wrong.is_empty(),
            "frame {index}: {} openings in a wrong tube, e.g. {:?}",
            wrong.len(),
            &wrong[..wrong.len().min(5)]
        );
        let pose = outcome.camera_from_world.unwrap();
        let (centre, true_centre) = (pose.inverse().translation, truth.inverse().translation);
        let off = (centre - true_centre).norm();
        eprintln!("frame {index}: the sheet puts the camera {off:.2} mm from where it is");
        assert!(
            off < 10.0,
            "frame {index}: camera {centre:?}, truly {true_centre:?}"
        );
    }
}

/// What a real sheet shows besides its tubes (weld crowns, stains and deposits, droplets, the
/// lamp's glint on the wet metal) on the default view: still absolute, every matched opening in
/// its true tube, the camera where it is.
#[test]
fn a_sheet_with_crowns_stains_droplets_and_a_glint_registers_absolutely() {
    let sim = scenario(&[(
        "[robot]",
        "[sheet.surface]\nweld_crown_mm = 2.0\nstain_contrast = 0.5\ndroplets_per_m2 = 600.0\ngloss = 1.0\nseed = 5\n\n[robot]",
    )]);
    let core = core();
    let (outcome, truth, _) = register(&sim, &core, 0);
    let reg = outcome
        .registration
        .as_ref()
        .unwrap_or_else(|| panic!("{:?}", outcome.failure));
    let fit = outcome.fit.as_ref().unwrap();
    eprintln!(
        "{} openings, {} on the lattice, RMS {:.3} px; {} cells without an opening, {} unexplained, margin {}",
        outcome.openings_px.len(),
        fit.matched.len(),
        fit.rms_px,
        reg.informative_cells,
        reg.best.mismatches,
        reg.margin
    );
    assert_eq!(outcome.state, SheetState::Absolute);
    let wrong = fit
        .matched
        .iter()
        .filter(|&&(a, b, i)| {
            tube_at(core.grid(), reg, a, b).map(|t| t.0)
                != true_tube(
                    &truth,
                    &sim.session.world.camera.model,
                    &outcome.openings_px[i],
                )
        })
        .count();
    assert_eq!(wrong, 0, "of {} matched openings", fit.matched.len());
    let off = (outcome.camera_from_world.unwrap().inverse().translation
        - truth.inverse().translation)
        .norm();
    assert!(off < 10.0, "the camera {off:.1} mm off");
}

/// Plugs standing 8 mm proud, seen from 0.5 m off the field's axis: each head is off its bore
/// towards the camera, its side showing, so most plugged cells cannot be read where the sheet
/// is; looked for along the line of sight, most read plugged, and no tube in service does.
/// With the heads not looked for (`plug_max_proud_mm = 0`) under half of them read (the test
/// can fail).
#[test]
fn plugs_standing_proud_are_read_along_the_line_of_sight() {
    let dir = std::env::temp_dir().join(format!("sgloc-proud-sheet-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let oblique = [
        (
            "position_mm = [1400.0, 800.0, -1450.0]",
            "position_mm = [900.0, 800.0, -1000.0]",
        ),
        (
            "look_at_mm = [1400.0, 800.0, 0.0]",
            "look_at_mm = [1300.0, 800.0, 0.0]",
        ),
    ];
    // The claws' tubes along the path stay unplugged; one tube in 25 of the rest in view is.
    let claws: std::collections::HashSet<_> = scenario(&oblique)
        .session
        .frames
        .iter()
        .flat_map(|f| f.claws.iter().map(|c| c.tube))
        .collect();
    let mut plugged = std::collections::HashSet::new();
    let mut csv = String::from("row,col,x_mm,y_mm,status\n");
    for (k, t) in hualong_one().tubes().iter().enumerate() {
        let near = (t.centre_mm - Point2::new(1300.0, 800.0)).norm() < 700.0;
        let plug = near && k % 25 == 0 && !claws.contains(&t.id);
        if plug {
            plugged.insert(t.id);
        }
        csv += &format!(
            "{},{},{:.4},{:.4},{}\n",
            t.id.row,
            t.id.col,
            t.centre_mm.x,
            t.centre_mm.y,
            if plug { "plugged" } else { "ok" }
        );
    }
    let map = dir.join("map.csv");
    std::fs::write(&map, csv).unwrap();
    let mut edits = oblique.to_vec();
    let with_map = format!("divider_thickness_mm = 50.0\nmap = \"{}\"", map.display());
    edits.push(("divider_thickness_mm = 50.0", &with_map));
    edits.push((
        "[robot]",
        "[sheet.surface]\nplug_albedo = 0.7\nplug_proud_mm = 8.0\n\n[robot]",
    ));
    let sim = scenario(&edits);
    let read = |max_proud: f64| {
        let text = format!("camera = \"unused\"\ntube_inner_diameter_mm = 15.46\ntube_outer_diameter_mm = 17.48\nplug_max_proud_mm = {max_proud}");
        let core = SheetCore::new(
            sim_camera(&sim),
            SheetGrid::new(&TubeSheet::Lattice(hualong_one())).unwrap(),
            toml::from_str(&text).unwrap(),
        );
        let (outcome, truth, _) = register(&sim, &core, 0);
        let fit = outcome
            .fit
            .as_ref()
            .unwrap_or_else(|| panic!("{:?}", outcome.failure));
        // Each predicted cell's tube, from the truth: (plugs in view, read plugged; tubes in
        // service read plugged).
        let (mut in_view, mut read, mut false_plugs) = (0, 0, 0);
        for &(a, b, px) in &fit.unmatched {
            let Some(tube) = true_tube(&truth, &sim.session.world.camera.model, &px) else {
                continue;
            };
            let seen_plugged = outcome.observed.iter().any(|c| {
                (c.a, c.b) == (a, b) && c.seen == sgloc_geometry::registration::CellSeen::Plugged
            });
            if plugged.contains(&tube) {
                in_view += 1;
                read += usize::from(seen_plugged);
            } else if seen_plugged && !claws.contains(&tube) {
                eprintln!("  tube {tube} in service read plugged at {px:?}");
                false_plugs += 1;
            }
        }
        eprintln!("plug heads looked for to {max_proud} mm: {read} of {in_view} plugs in view read plugged, {false_plugs} tubes in service read plugged");
        (in_view, read, false_plugs)
    };
    let (in_view, read_along, false_plugs) = read(12.0);
    assert!(in_view >= 20, "{in_view} plugs in view");
    assert!(
        read_along * 10 >= in_view * 8,
        "{read_along} of {in_view} read along the line of sight"
    );
    let (_, read_flat, flat_false) = read(0.0);
    assert!(
        false_plugs <= flat_false + 1,
        "{false_plugs} tubes in service read plugged ({flat_false} where the sheet is)"
    );
    assert!(
        read_flat * 2 < in_view,
        "{read_flat} of {in_view} read where the sheet is"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_camera_aimed_into_the_field_registers_only_relatively() {
    // 0.6 m below the middle of the field with a 40° lens: no outline, lane or plug in view.
    let sim = scenario(&[
        ("hfov_deg = 89.0", "hfov_deg = 40.0"),
        (
            "position_mm = [1400.0, 800.0, -1450.0]",
            "position_mm = [1500.0, 700.0, -600.0]",
        ),
        (
            "look_at_mm = [1400.0, 800.0, 0.0]",
            "look_at_mm = [1500.0, 700.0, 0.0]",
        ),
    ]);
    // This lens is not the calibrated one: the core gets the scenario's own (true) camera.
    let truth_camera = sim_camera(&sim);
    let params: SheetParams = toml::from_str(
        "camera = \"unused\"\ntube_inner_diameter_mm = 15.46\ntube_outer_diameter_mm = 17.48",
    )
    .unwrap();
    let core = SheetCore::new(
        truth_camera,
        SheetGrid::new(&TubeSheet::Lattice(hualong_one())).unwrap(),
        params,
    );
    let (outcome, _, _) = register(&sim, &core, 0);
    let reg = outcome
        .registration
        .as_ref()
        .unwrap_or_else(|| panic!("{:?}", outcome.failure));
    eprintln!(
        "inside the field: {} cells without an opening, margin {}",
        reg.informative_cells, reg.margin
    );
    assert_eq!(outcome.state, SheetState::Relative);
}

fn sim_camera(sim: &Simulator) -> CameraModel {
    sim.session.world.camera.model.clone()
}

#[test]
#[ignore]
fn steps_of_the_opening_search() {
    let sim = scenario(&[]);
    let (frame, _) = sim.render(0).unwrap();
    let image = sgloc_sim::to_mat(&frame).unwrap();
    let settings = sgloc_sheet::openings::OpeningSettings::default();
    for _ in 0..3 {
        let t = std::time::Instant::now();
        let found = sgloc_sheet::openings::find_openings(&image, &settings).unwrap();
        eprintln!(
            "find_openings {:.1} ms ({} openings, window {})",
            t.elapsed().as_secs_f64() * 1e3,
            found.centres_px.len(),
            found.window_px
        );
        let t = std::time::Instant::now();
        let mut binary = opencv::core::Mat::default();
        opencv::imgproc::adaptive_threshold(
            &image,
            &mut binary,
            255.0,
            opencv::imgproc::ADAPTIVE_THRESH_MEAN_C,
            opencv::imgproc::THRESH_BINARY_INV,
            31,
            9.0,
        )
        .unwrap();
        eprintln!("  threshold {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
        let t = std::time::Instant::now();
        let (mut l, mut st, mut c) = (
            opencv::core::Mat::default(),
            opencv::core::Mat::default(),
            opencv::core::Mat::default(),
        );
        opencv::imgproc::connected_components_with_stats(
            &binary,
            &mut l,
            &mut st,
            &mut c,
            8,
            opencv::core::CV_32S,
        )
        .unwrap();
        eprintln!("  components {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
        let core = core();
        let t = std::time::Instant::now();
        let fit = sgloc_geometry::registration::fit_lattice(
            core.camera(),
            core.grid().kind,
            25.0,
            &found.centres_px,
            &Default::default(),
        )
        .unwrap();
        eprintln!(
            "  lattice {:.1} ms ({} matched)",
            t.elapsed().as_secs_f64() * 1e3,
            fit.matched.len()
        );
    }
}

/// A scene of one's own through the core: `SGLOC_SHEET_SCENE=SCENARIO.toml [SGLOC_SHEET_MAP=tubes.csv]
/// [SGLOC_SHEET_FRAME=N] [SGLOC_SHEET_CAMERA=camera.yml] [SGLOC_SHEET_SAVE=frame.png] cargo test --release -p sgloc-sim --test sheet -- --ignored one_scene --nocapture`.
#[test]
#[ignore]
fn one_scene() {
    let Ok(path) = std::env::var("SGLOC_SHEET_SCENE") else {
        return;
    };
    let sim = Simulator::load(Path::new(&path)).unwrap();
    let sheet = match std::env::var("SGLOC_SHEET_MAP") {
        Ok(map) => {
            TubeSheet::Map(sgloc_geometry::tubesheet::TubeMap::load(Path::new(&map), 25.0).unwrap())
        }
        Err(_) => TubeSheet::Lattice(hualong_one()),
    };
    let params: SheetParams = toml::from_str(
        "camera = \"unused\"\ntube_inner_diameter_mm = 15.46\ntube_outer_diameter_mm = 17.48",
    )
    .unwrap();
    let camera = match std::env::var("SGLOC_SHEET_CAMERA") {
        Ok(file) => CameraModel::load(Path::new(&file)).unwrap(),
        Err(_) => sim.session.world.camera.model.clone(),
    };
    let core = SheetCore::new(camera, SheetGrid::new(&sheet).unwrap(), params);
    let index = std::env::var("SGLOC_SHEET_FRAME").map_or(0, |f| f.parse().unwrap());
    let (outcome, truth, ms) = register(&sim, &core, index);
    // SGLOC_SHEET_SAVE=frame.png keeps the frame.
    // SGLOC_SHEET_SAVE=frame.png keeps the frame, the openings drawn on it: matched green, the
    // others red.
    if let Ok(file) = std::env::var("SGLOC_SHEET_SAVE") {
        let (frame, _) = sim.render(index).unwrap();
        let grey = sgloc_sim::to_mat(&frame).unwrap();
        let mut colour = opencv::core::Mat::default();
        opencv::imgproc::cvt_color_def(&grey, &mut colour, opencv::imgproc::COLOR_GRAY2BGR)
            .unwrap();
        let matched: std::collections::HashSet<usize> = outcome
            .fit
            .iter()
            .flat_map(|f| f.matched.iter().map(|m| m.2))
            .collect();
        for (i, p) in outcome.openings_px.iter().enumerate() {
            let c = if matched.contains(&i) {
                opencv::core::Scalar::new(0.0, 200.0, 0.0, 0.0)
            } else {
                opencv::core::Scalar::new(0.0, 0.0, 255.0, 0.0)
            };
            opencv::imgproc::circle(
                &mut colour,
                opencv::core::Point::new(p.x as i32, p.y as i32),
                3,
                c,
                -1,
                opencv::imgproc::LINE_8,
                0,
            )
            .unwrap();
        }
        opencv::imgcodecs::imwrite(&file, &colour, &opencv::core::Vector::new()).unwrap();
    }
    let fit = outcome.fit.as_ref();
    eprintln!(
        "{} openings; fit {:?}; {ms:.0} ms",
        outcome.openings_px.len(),
        fit.map(|f| (f.matched.len(), f.rms_px))
    );
    if let Some(why) = &outcome.failure {
        eprintln!("  failure: {why}");
    }
    let t = outcome.timings;
    let step_ms = |ns: u64| ns as f64 * 1e-6;
    eprintln!(
        "  openings {:.1} ms, lattice {:.1} ms, cells {:.1} ms, search {:.1} ms",
        step_ms(t.openings_ns),
        step_ms(t.lattice_ns),
        step_ms(t.cells_ns),
        step_ms(t.search_ns)
    );
    if let (Some(fit), Some(reg)) = (fit, outcome.registration.as_ref()) {
        eprintln!(
            "state {:?}, informative {}, best {:?}, runner-up {:?}",
            outcome.state, reg.informative_cells, reg.best, reg.runner_up
        );
        let wrong = fit
            .matched
            .iter()
            .filter(|&&(a, b, i)| {
                tube_at(core.grid(), reg, a, b).map(|t| t.0)
                    != true_tube(
                        &truth,
                        &sim.session.world.camera.model,
                        &outcome.openings_px[i],
                    )
            })
            .count();
        eprintln!(
            "{wrong} of {} matched openings in a wrong tube",
            fit.matched.len()
        );
        if std::env::var("SGLOC_SHEET_VERBOSE").is_ok() {
            for &(a, b, i) in &fit.matched {
                let (got, want) = (
                    tube_at(core.grid(), reg, a, b).map(|t| t.0),
                    true_tube(
                        &truth,
                        &sim.session.world.camera.model,
                        &outcome.openings_px[i],
                    ),
                );
                if got != want {
                    let hit = sgloc_geometry::pose::pixel_on_plane(
                        &sim.session.world.camera.model,
                        &truth,
                        &outcome.openings_px[i],
                        0.0,
                    )
                    .ok();
                    let nearest = hit.and_then(|h| {
                        hualong_one()
                            .without_exclusions()
                            .snap(&Point2::new(h.x, h.y))
                    });
                    eprintln!("  cell ({a}, {b}) at {:?}: {got:?}, truly {want:?} (on the sheet at {hit:?}, the nearest tube {nearest:?})", outcome.openings_px[i]);
                }
            }
        }
        // The cells the registered placement does not explain, by what was seen and what the
        // site has there (and where, with SGLOC_SHEET_VERBOSE).
        let mut tally = std::collections::BTreeMap::new();
        for c in &outcome.observed {
            let status = tube_at(core.grid(), reg, c.a, c.b).map(|t| t.1);
            let explained = match (c.seen, status) {
                (
                    sgloc_geometry::registration::CellSeen::Open,
                    Some(sgloc_geometry::tubesheet::TubeStatus::InService),
                ) => true,
                (sgloc_geometry::registration::CellSeen::Plugged, Some(s)) => {
                    s != sgloc_geometry::tubesheet::TubeStatus::InService
                }
                (sgloc_geometry::registration::CellSeen::Empty, None) => true,
                _ => false,
            };
            if !explained {
                *tally
                    .entry(format!("{:?} where the site has {status:?}", c.seen))
                    .or_insert(0) += 1;
                if std::env::var("SGLOC_SHEET_VERBOSE").is_ok() {
                    let px = fit
                        .unmatched
                        .iter()
                        .find(|u| (u.0, u.1) == (c.a, c.b))
                        .map(|u| u.2);
                    let hit = px.and_then(|px| {
                        sgloc_geometry::pose::pixel_on_plane(
                            &sim.session.world.camera.model,
                            &truth,
                            &px,
                            0.0,
                        )
                        .ok()
                    });
                    eprintln!("  cell ({}, {}) {:?} at {px:?}: site {status:?}; the true camera's ray meets the sheet at {hit:?}", c.a, c.b, c.seen);
                }
            }
        }
        eprintln!("unexplained: {tally:?}");
        // What was seen at the cells the placement has a plug in (a plug read as nothing says
        // nothing; read as cladding it costs the placement).
        let mut plugs = std::collections::BTreeMap::new();
        for &(a, b, _) in &fit.unmatched {
            if tube_at(core.grid(), reg, a, b).map(|t| t.1)
                == Some(sgloc_geometry::tubesheet::TubeStatus::Plugged)
            {
                let seen = outcome
                    .observed
                    .iter()
                    .find(|c| (c.a, c.b) == (a, b))
                    .map(|c| format!("{:?}", c.seen));
                *plugs
                    .entry(seen.unwrap_or_else(|| "nothing".into()))
                    .or_insert(0) += 1;
            }
        }
        eprintln!("the placement's plugs in view, seen as: {plugs:?}");
        // And under the truth's placement (the tube the true camera sees at each cell's pixel;
        // a tube map's plugs are not looked up here).
        let mut under_truth = std::collections::BTreeMap::new();
        for c in &outcome.observed {
            let px = fit
                .unmatched
                .iter()
                .find(|u| (u.0, u.1) == (c.a, c.b))
                .map(|u| u.2)
                .or_else(|| {
                    fit.matched
                        .iter()
                        .find(|m| (m.0, m.1) == (c.a, c.b))
                        .map(|m| outcome.openings_px[m.2])
                });
            let Some(px) = px else { continue };
            let tube = true_tube(&truth, &sim.session.world.camera.model, &px);
            let wrong = match c.seen {
                sgloc_geometry::registration::CellSeen::Open => tube.is_none(),
                sgloc_geometry::registration::CellSeen::Empty => tube.is_some(),
                sgloc_geometry::registration::CellSeen::Plugged => false,
            };
            if wrong {
                *under_truth.entry(format!("{:?}", c.seen)).or_insert(0) += 1;
                if std::env::var("SGLOC_SHEET_VERBOSE").is_ok() {
                    eprintln!(
                        "  under the truth: cell ({}, {}) {:?} at ({:.0}, {:.0}), truly {tube:?}",
                        c.a, c.b, c.seen, px.x, px.y
                    );
                }
            }
        }
        eprintln!("unexplained under the truth's placement: {under_truth:?}");
    }
}
