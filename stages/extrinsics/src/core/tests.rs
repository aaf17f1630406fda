use super::*;
use nalgebra::{Rotation3, Vector2, Vector3};
use sgloc_geometry::claw::marker_corners;
use sgloc_geometry::extrinsics::sheet_shift_px;
use sgloc_geometry::tubesheet::hualong_one;
use sgloc_msgs::{
    InstallVerdict, SheetState, SnappedClaw, SnappedClaws, CLAW_SNAPPED, INSTALL_CLAW_OFF_PATTERN,
    INSTALL_CLAW_PATTERN_PLACED, INSTALL_CLAW_WORST_FIT,
};

fn camera() -> CameraModel {
    CameraModel::new(
        1300.0,
        1300.0,
        1280.0,
        720.0,
        Default::default(),
        2560,
        1440,
    )
}

fn truth_pose(pan: f64) -> Pose {
    let r = Rotation3::from_euler_angles(0.01, pan, 0.02);
    Pose {
        rotation: r,
        translation: -(r * Vector3::new(1400.0, 800.0, -1450.0)),
    }
}

fn sheet() -> TubeSheet {
    TubeSheet::Lattice(hualong_one())
}

const INSTALL: [(u32, TubeId); 4] = [
    (1, TubeId { row: 41, col: 43 }),
    (2, TubeId { row: 41, col: 25 }),
    (3, TubeId { row: 36, col: 25 }),
    (4, TubeId { row: 36, col: 43 }),
];

/// Markers of claws standing in `tubes`, seen by `pose`, each at its own yaw.
fn markers(pose: &Pose, tubes: &[(u32, TubeId)]) -> Vec<(u32, [Point2<f64>; 4])> {
    markers_turned(pose, tubes, 0.0)
}

/// `markers`, each turned `turn` rad more about its claw (its leg turned as the body moved).
fn markers_turned(pose: &Pose, tubes: &[(u32, TubeId)], turn: f64) -> Vec<(u32, [Point2<f64>; 4])> {
    markers_off(pose, tubes, turn, None)
}

/// `markers_turned`, with one claw's marker plate off its claw by `(claw, offset)`: the
/// offset is on the sheet when the marker is not turned, and turns with it.
fn markers_off(
    pose: &Pose,
    tubes: &[(u32, TubeId)],
    turn: f64,
    knocked: Option<(u32, Vector2<f64>)>,
) -> Vec<(u32, [Point2<f64>; 4])> {
    let robot = RobotModel::paper_default();
    tubes
        .iter()
        .map(|(claw, tube)| {
            let spec = robot.claw(*claw).unwrap();
            let mut c = sheet().centre(*tube).unwrap();
            if let Some((_, by)) = knocked.filter(|(k, _)| k == claw) {
                c += nalgebra::Rotation2::new(turn) * by;
            }
            let yaw = 0.3 * *claw as f64 - 0.5 + turn;
            let mut px = [Point2::origin(); 4];
            for (o, m) in px.iter_mut().zip(marker_corners(45.0).iter()) {
                let local = Vector2::new(m.x, -m.y);
                let turned = nalgebra::Rotation2::new(yaw) * local;
                let w =
                    nalgebra::Point3::new(c.x + turned.x, c.y + turned.y, -spec.marker_depth_mm);
                *o = camera().project(&pose.transform(&w)).unwrap();
            }
            (spec.marker_id, px)
        })
        .collect()
}

fn core(dynamic: bool) -> ExtrinsicsCore {
    ExtrinsicsCore::new(
        camera(),
        RobotModel::paper_default(),
        sheet(),
        Settings {
            method: Method::Plane,
            dynamic_update: dynamic,
            corner_sigma_px: 0.1,
            camera_move_threshold_px: 4.0,
            camera_move_frames: 2,
            max_install_rms_px: 2.0,
            sheet_connected: false,
            sheet_move_threshold_px: 1.0,
            marker_offset_mm: 3.0,
        },
    )
}

fn input(sequence: u64, markers: Vec<(u32, [Point2<f64>; 4])>, gait: Vec<GaitEvent>) -> FrameInput {
    FrameInput {
        sequence,
        capture_time_ns: sequence * 10,
        markers,
        anchored_mask: Some(0b1111),
        gait,
    }
}

#[test]
fn install_needs_three_markers_and_names_the_missing_claws() {
    let mut core = core(true);
    core.set_install(INSTALL.to_vec()).unwrap();
    let out = core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL[..2]), vec![]));
    assert_eq!(out.changes.len(), 1);
    assert_eq!(out.changes[0].reason, ExtrinsicsReason::Waiting);
    assert_eq!(out.changes[0].missing_claws, vec![3, 4]);
    assert!(out.changes[0].message.contains("[3, 4]"));
    assert_eq!(out.estimates.extrinsics_version, 0);
    // The same frame again says nothing new.
    assert!(core
        .frame(&input(1, markers(&truth_pose(0.0), &INSTALL[..2]), vec![]))
        .changes
        .is_empty());
    let out = core.frame(&input(2, markers(&truth_pose(0.0), &INSTALL[..3]), vec![]));
    assert_eq!(out.changes[0].reason, ExtrinsicsReason::Install);
    let got = out.changes[0].current.as_ref().unwrap().camera_from_world;
    assert!((got.inverse().translation - truth_pose(0.0).inverse().translation).norm() < 1e-4);
    // Every seen claw is estimated at its tube.
    for (claw, e) in &out.claws {
        let tube = INSTALL.iter().find(|(c, _)| c == claw).unwrap().1;
        assert!((e.position_mm - sheet().centre(tube).unwrap()).norm() < 1e-4);
    }
    assert!(core
        .set_install(vec![(9, TubeId { row: 1, col: 1 })])
        .is_err());
}

/// An entry naming a cell no claw anchors in is refused saying what the cell is, in the
/// plant's numbering: a sleeved tube, a tie rod's cell, a cell off the sheet.
#[test]
fn an_entry_in_a_cell_that_takes_no_claw_says_what_the_cell_is() {
    use sgloc_geometry::numbering::{Numbering, TubeNames};
    use sgloc_geometry::tubesheet::TubeMap;
    let (sleeved, rod) = (INSTALL[0].1, INSTALL[1].1);
    let mut csv = String::from("row,col,x_mm,y_mm,status\n");
    for t in hualong_one().tubes() {
        let status = if t.id == sleeved {
            "sleeved"
        } else if t.id == rod {
            "tie_rod"
        } else {
            "ok"
        };
        csv += &format!(
            "{},{},{:.4},{:.4},{status}\n",
            t.id.row, t.id.col, t.centre_mm.x, t.centre_mm.y
        );
    }
    let sheet = TubeSheet::Map(
        TubeMap::from_csv(&csv, 25.0)
            .unwrap()
            .with_lattice(&hualong_one())
            .unwrap(),
    );
    let numbering = Numbering {
        format: "T{row}/{col}".into(),
        ..Numbering::default()
    };
    let names = TubeNames::new(&sheet, &numbering).unwrap();
    let mut core = ExtrinsicsCore {
        sheet,
        ..core(true)
    }
    .with_names(names);
    let e = core.set_install(INSTALL.to_vec()).unwrap_err().to_string();
    assert!(
        e.contains("claw 1: tube T41/43 is sleeved (no claw anchors there)"),
        "{e}"
    );
    let e = core
        .set_install(INSTALL[1..].to_vec())
        .unwrap_err()
        .to_string();
    assert!(e.contains("claw 2: tube T41/25 is tie rod"), "{e}");
    let e = core
        .set_install(vec![
            (1, TubeId { row: 900, col: 1 }),
            INSTALL[2],
            INSTALL[3],
        ])
        .unwrap_err()
        .to_string();
    assert!(e.contains("is not a tube of the sheet"), "{e}");
}

fn snapped_at(sequence: u64, tubes: &[(u32, TubeId)]) -> SnappedClaws {
    let mut s = SnappedClaws {
        sequence,
        events: EVENT_CYCLE_COMPLETE,
        cycle: 1,
        ..Default::default()
    };
    for (i, (claw, t)) in tubes.iter().enumerate() {
        s.claws[i] = SnappedClaw {
            claw: *claw,
            claw_flags: CLAW_SEEN | CLAW_ANCHORED | CLAW_SNAPPED,
            tube_row: t.row,
            tube_col: t.col,
            ..Default::default()
        };
    }
    s.claw_count = tubes.len() as u32;
    s
}

/// After an outage one frame brings the events of cycles it did not see: a cycle whose
/// claws were released again is unchecked, and the frame is no cycle's check; a frame
/// with a completion and no release after it is that cycle's check.
#[test]
fn a_frame_after_an_outage_is_no_check_of_the_cycles_it_missed() {
    let mut core = core(true);
    core.set_install(INSTALL.to_vec()).unwrap();
    core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
    let event = |kind: GaitEventKind, cycle: u32| GaitEvent {
        kind: kind as u32,
        cycle,
        ..Default::default()
    };
    let released = GaitEvent {
        kind: GaitEventKind::LegReleased as u32,
        cycle: 0,
        claw: 1,
        ..Default::default()
    };
    let mut missed = Vec::new();
    for cycle in 1..=2 {
        missed.extend([
            event(GaitEventKind::CycleStarted, cycle),
            released,
            event(GaitEventKind::CycleComplete, cycle),
        ]);
    }
    missed.extend([event(GaitEventKind::CycleStarted, 3), released]);
    let out = core.frame(&input(40, vec![], missed));
    assert_eq!(
        out.estimates.events & EVENT_CYCLE_COMPLETE,
        0,
        "mid-cycle 3, a claw in the air: no check"
    );
    assert_eq!(out.estimates.cycle, 3);
    assert_eq!(out.unchecked_cycles, vec![1, 2]);
    // Cycle 3 completes; the frame of its completion is skipped, and the next one comes
    // as the body starts cycle 4 (no claw released yet): it is cycle 3's check.
    let out = core.frame(&input(
        41,
        vec![],
        vec![
            event(GaitEventKind::CycleComplete, 3),
            event(GaitEventKind::CycleStarted, 4),
        ],
    ));
    assert_eq!(
        out.estimates.events & EVENT_CYCLE_COMPLETE,
        EVENT_CYCLE_COMPLETE
    );
    assert_eq!(out.estimates.cycle, 3);
    assert!(out.unchecked_cycles.is_empty());
    let out = core.frame(&input(42, vec![], vec![]));
    assert_eq!(out.estimates.cycle, 4);
}

fn sheet_fix(pose: Pose, state: SheetState) -> SheetFix {
    SheetFix {
        camera_from_world: pose,
        state,
        fits: true,
        sequence: 0,
        capture_time_ns: 0,
    }
}

fn moved(tubes: &[(u32, TubeId)], rows: i32, cols: i32) -> Vec<(u32, TubeId)> {
    tubes
        .iter()
        .map(|(c, t)| {
            (
                *c,
                TubeId {
                    row: t.row + rows,
                    col: t.col + cols,
                },
            )
        })
        .collect()
}

/// An entry the sheet contradicts is refused before anything is installed, naming each
/// claw with its entered tube and the sheet's: the whole pattern moved a step each way, and
/// one claw mistyped; the true entry is installed and verified.
#[test]
fn an_install_the_sheet_contradicts_is_refused_naming_both_tubes() {
    let seen = jittered(markers(&truth_pose(0.0), &INSTALL), 0.2, 3);
    let fix = sheet_fix(truth_pose(0.0), SheetState::Absolute);
    // The pattern one step along the rows, the columns, the diagonal, and each claw alone.
    // Each wrong entry, with the step the whole pattern was moved by (none: one claw).
    type Entry = Vec<(u32, TubeId)>;
    let mut wrong: Vec<(Entry, Option<(i32, i32)>)> =
        [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (-1, -1)]
            .iter()
            .map(|&(r, c)| (moved(&INSTALL, r, c), Some((r, c))))
            .collect();
    for k in 0..INSTALL.len() {
        let mut one = INSTALL.to_vec();
        one[k].1.col += 1;
        wrong.push((one, None));
    }
    for (entry, shift) in wrong {
        let mut ext = core(true);
        ext.set_sheet(fix);
        ext.set_install(entry.clone()).unwrap();
        let out = ext.frame(&input(0, seen.clone(), vec![]));
        let check = out.install_check.expect("an answer");
        assert_eq!(
            InstallVerdict::from_u32(check.verdict),
            Some(InstallVerdict::RefusedBySheet),
            "{entry:?}"
        );
        assert!(
            ext.current().is_none() && !ext.install_pending(),
            "nothing installed from {entry:?}"
        );
        assert_eq!(
            out.estimates
                .claws()
                .iter()
                .filter(|c| c.claw_flags & CLAW_SEEN != 0)
                .count(),
            0,
            "no claw placed"
        );
        let message = &out.changes.last().unwrap().message;
        for ((claw, entered), (_, truth)) in entry.iter().zip(INSTALL.iter()) {
            if entered != truth {
                assert!(
                    message.contains(&format!(
                        "claw {claw} entered {entered}, the sheet sees it in {truth}"
                    )),
                    "{message}"
                );
            }
        }
        assert_eq!(check.pattern_shifted != 0, shift.is_some(), "{message}");
        if let Some((r, c)) = shift {
            assert_eq!((check.shift_rows, check.shift_cols), (r, c));
            assert!(message.contains("whole pattern"), "{message}");
        }
    }
    let mut ext = core(true);
    ext.set_sheet(fix);
    ext.set_install(INSTALL.to_vec()).unwrap();
    let out = ext.frame(&input(0, seen.clone(), vec![]));
    assert_eq!(
        out.install_check.map(|c| c.verdict),
        Some(InstallVerdict::Verified as u32)
    );
    assert!(ext.current().is_some());
    // A registration of a frame long before the install's is no check of it (the stage
    // waits for the sheet's view of the install's frame): the entry stands, unverified.
    let mut ext = core(true);
    ext.set_sheet(fix);
    ext.set_install(moved(&INSTALL, 1, 0)).unwrap();
    let out = ext.frame(&input(SHEET_FIX_FRAMES + 10, seen.clone(), vec![]));
    assert_eq!(
        out.install_check.map(|c| c.verdict),
        Some(InstallVerdict::Unverified as u32)
    );
    // Only relative: the entry stands, unverified.
    let mut ext = core(true);
    ext.set_sheet(sheet_fix(truth_pose(0.0), SheetState::Relative));
    ext.set_install(moved(&INSTALL, 1, 0)).unwrap();
    let out = ext.frame(&input(0, seen, vec![]));
    assert_eq!(
        out.install_check.map(|c| c.verdict),
        Some(InstallVerdict::Unverified as u32)
    );
    assert!(out.changes.last().unwrap().message.contains("UNVERIFIED"));
}

/// Without a sheet, markers that do not fit an entry holding the claw pattern (claw k's
/// leg stands a tube off the pattern, the entry says it does not) leave the solve far above
/// the corner noise: refused, naming that claw. The true entry at the same noise is
/// installed.
#[test]
fn an_install_the_markers_do_not_fit_is_refused_naming_the_claw() {
    for k in 0..INSTALL.len() {
        let mut standing = INSTALL.to_vec();
        standing[k].1.row += 1;
        let seen = jittered(markers(&truth_pose(0.0), &standing), 0.3, 5);
        let mut ext = core(true);
        ext.set_install(INSTALL.to_vec()).unwrap();
        let out = ext.frame(&input(0, seen.clone(), vec![]));
        let check = out.install_check.expect("an answer");
        assert_eq!(
            InstallVerdict::from_u32(check.verdict),
            Some(InstallVerdict::RefusedResidual),
            "claw {}",
            INSTALL[k].0
        );
        assert!(ext.current().is_none());
        let worst = check
            .claws()
            .iter()
            .find(|c| c.flags & INSTALL_CLAW_WORST_FIT != 0)
            .map(|c| c.claw);
        assert_eq!(worst, Some(INSTALL[k].0), "rms {}", check.rms_px);
        assert!(out.changes.last().unwrap().message.contains(&format!(
            "check claw {}'s tube {}",
            INSTALL[k].0, INSTALL[k].1
        )));
    }
    let seen = jittered(markers(&truth_pose(0.0), &INSTALL), 0.3, 5);
    let mut ext = core(true);
    ext.set_install(INSTALL.to_vec()).unwrap();
    let out = ext.frame(&input(0, seen, vec![]));
    assert_eq!(
        out.install_check.map(|c| c.verdict),
        Some(InstallVerdict::Unverified as u32)
    );
}

/// An entry off the robot's claw pattern is refused whether or not the camera sees the
/// claw's marker or the sheet can place it: one claw of four a tube off is named with the
/// tube the other three put it in (with and without its marker, with an absolute sheet and
/// with none); one of three is named with the two it disagrees with. Nothing is installed.
#[test]
fn an_install_off_the_claw_pattern_is_refused_naming_the_claw() {
    let all = jittered(markers(&truth_pose(0.0), &INSTALL), 0.2, 7);
    let fix = sheet_fix(truth_pose(0.0), SheetState::Absolute);
    for k in 0..INSTALL.len() {
        for (dr, dc) in [(1, 0), (-1, 0), (0, 1), (0, -1)] {
            let mut entry = INSTALL.to_vec();
            entry[k].1.row += dr;
            entry[k].1.col += dc;
            let claw = entry[k].0;
            let spec = RobotModel::paper_default().claw(claw).unwrap().clone();
            // Its marker unseen: neither the sheet nor the solve can check it.
            let unseen: Vec<_> = all
                .iter()
                .filter(|(id, _)| *id != spec.marker_id)
                .cloned()
                .collect();
            for (sheet, seen) in [
                (Some(fix), unseen.clone()),
                (None, unseen),
                (None, all.clone()),
            ] {
                let mut ext = core(true);
                if let Some(f) = sheet {
                    ext.set_sheet(f);
                }
                ext.set_install(entry.clone()).unwrap();
                let out = ext.frame(&input(0, seen, vec![]));
                let check = out.install_check.expect("an answer");
                assert_eq!(
                    InstallVerdict::from_u32(check.verdict),
                    Some(InstallVerdict::RefusedByPattern),
                    "{entry:?}"
                );
                assert!(ext.current().is_none() && !ext.install_pending());
                let named = check
                    .claws()
                    .iter()
                    .find(|c| c.flags & INSTALL_CLAW_OFF_PATTERN != 0)
                    .expect("the claw off the pattern");
                assert_eq!(named.claw, claw);
                assert!(named.flags & INSTALL_CLAW_PATTERN_PLACED != 0);
                assert_eq!(
                    (named.pattern_row, named.pattern_col),
                    (INSTALL[k].1.row, INSTALL[k].1.col)
                );
                let change = out.changes.last().unwrap();
                assert!(change.refused);
                assert!(
                    change.message.contains(&format!(
                        "claw {claw} entered {}, but the robot's claw pattern puts it in {}",
                        entry[k].1, INSTALL[k].1
                    )),
                    "{}",
                    change.message
                );
            }
        }
    }
    // Three claws entered, one off: two against one, so no claw is named as the one off.
    let mut three = INSTALL[..3].to_vec();
    three[0].1.col += 1;
    let mut ext = core(true);
    ext.set_install(three).unwrap();
    let out = ext.frame(&input(0, all.clone(), vec![]));
    let check = out.install_check.expect("an answer");
    assert_eq!(check.verdict, InstallVerdict::RefusedByPattern as u32);
    let message = &out.changes.last().unwrap().message;
    assert!(message.contains("no three claws agree"), "{message}");
    assert!(check
        .claws()
        .iter()
        .all(|c| c.flags & INSTALL_CLAW_PATTERN_PLACED == 0));
    // The true entry holds the pattern with a claw's marker unseen: installed.
    let mut ext = core(true);
    ext.set_install(INSTALL.to_vec()).unwrap();
    let out = ext.frame(&input(0, all[1..].to_vec(), vec![]));
    assert_eq!(
        out.install_check.map(|c| c.verdict),
        Some(InstallVerdict::Unverified as u32)
    );
}

/// No count: the sheet's tubes are proposed (a dry run installs nothing), then installed.
#[test]
fn an_install_from_the_sheet_needs_an_absolute_registration() {
    let seen = markers(&truth_pose(0.0), &INSTALL);
    let mut ext = core(true);
    ext.set_sheet(sheet_fix(truth_pose(0.0), SheetState::Relative));
    ext.set_install_from_sheet(false);
    let out = ext.frame(&input(0, seen.clone(), vec![]));
    assert_eq!(
        out.install_check.map(|c| c.verdict),
        Some(InstallVerdict::SheetCannotSay as u32)
    );
    assert!(ext.current().is_none() && ext.install_pending());
    ext.set_sheet(sheet_fix(truth_pose(0.0), SheetState::Absolute));
    ext.set_install_from_sheet(true);
    let out = ext.frame(&input(1, seen.clone(), vec![]));
    let check = out.install_check.unwrap();
    assert_eq!(check.verdict, InstallVerdict::Proposed as u32);
    let proposed: Vec<(u32, TubeId)> = check
        .claws()
        .iter()
        .map(|c| {
            (
                c.claw,
                TubeId {
                    row: c.sheet_row,
                    col: c.sheet_col,
                },
            )
        })
        .collect();
    assert_eq!(proposed, INSTALL.to_vec());
    assert!(ext.current().is_none() && !ext.install_pending());
    ext.set_install_from_sheet(false);
    let out = ext.frame(&input(2, seen, vec![]));
    assert_eq!(
        out.install_check.map(|c| c.verdict),
        Some(InstallVerdict::Verified as u32)
    );
    let known = ext.known_install();
    assert_eq!(known, INSTALL.to_vec());
}

/// A claw the sheet puts a tube off the robot's claw pattern (its marker knocked onto the next
/// tube's place) is neither installed nor proposed from the sheet: refused, naming the claw,
/// the tube the sheet sees and the tube the other claws put it in.
#[test]
fn an_install_from_the_sheet_off_the_claw_pattern_is_refused() {
    let mut knocked = INSTALL.to_vec();
    knocked[1].1.col += 1;
    let seen = markers(&truth_pose(0.0), &knocked);
    for dry_run in [true, false] {
        let mut ext = core(true);
        ext.set_sheet(sheet_fix(truth_pose(0.0), SheetState::Absolute));
        ext.set_install_from_sheet(dry_run);
        let out = ext.frame(&input(0, seen.clone(), vec![]));
        let check = out.install_check.expect("an answer");
        assert_eq!(check.verdict, InstallVerdict::SheetCannotSay as u32);
        assert!(ext.current().is_none() && !ext.install_pending());
        let named = check
            .claws()
            .iter()
            .find(|c| c.flags & INSTALL_CLAW_OFF_PATTERN != 0)
            .expect("the claw off the pattern");
        assert_eq!(
            (named.claw, named.pattern_row, named.pattern_col),
            (2, INSTALL[1].1.row, INSTALL[1].1.col)
        );
        let change = out.changes.last().unwrap();
        assert!(change.refused);
        assert!(
            change.message.contains(&format!(
                "the sheet sees claw 2 in {}, but the robot's claw pattern puts it in {}",
                knocked[1].1, INSTALL[1].1
            )),
            "{}",
            change.message
        );
    }
}

/// Corners off by a fixed pseudo-random pattern of up to `px`.
fn jittered(
    mut m: Vec<(u32, [Point2<f64>; 4])>,
    px: f64,
    seed: u64,
) -> Vec<(u32, [Point2<f64>; 4])> {
    let mut state = seed;
    let mut next = || {
        state = state
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((state >> 33) as f64 / (1u64 << 31) as f64 - 0.5) * 2.0 * px
    };
    for (_, corners) in &mut m {
        for c in corners.iter_mut() {
            *c += Vector2::new(next(), next());
        }
    }
    m
}

/// Every claw stepped four columns on from its install tube (released and anchored again in
/// cycle 1): their tubes, and the gait events.
fn every_claw_stepped() -> (Vec<(u32, TubeId)>, Vec<GaitEvent>) {
    every_claw_stepped_on(&INSTALL, 1)
}

/// Every claw stepped four columns on from `tubes` in `cycle`.
fn every_claw_stepped_on(
    tubes: &[(u32, TubeId)],
    cycle: u32,
) -> (Vec<(u32, TubeId)>, Vec<GaitEvent>) {
    let moved: Vec<(u32, TubeId)> = tubes
        .iter()
        .map(|(c, t)| {
            (
                *c,
                TubeId {
                    row: t.row,
                    col: t.col + 4,
                },
            )
        })
        .collect();
    let gait = moved
        .iter()
        .flat_map(|(claw, _)| {
            [GaitEventKind::LegReleased, GaitEventKind::LegAnchored].map(|kind| GaitEvent {
                kind: kind as u32,
                cycle,
                claw: *claw,
                ..Default::default()
            })
        })
        .collect();
    (moved, gait)
}

/// An update that sees three claws solves the camera's turn about its centre: the head
/// crept between cycles, and the claw unseen comes back where the turned camera sees it,
/// nearer than a full pose solved from the three alone puts it.
#[test]
fn an_update_from_three_claws_solves_the_cameras_turn() {
    let mut core = core(true);
    core.set_install(INSTALL.to_vec()).unwrap();
    core.frame(&input(
        0,
        jittered(markers(&truth_pose(0.0), &INSTALL), 0.3, 1),
        vec![],
    ));
    let robot = RobotModel::paper_default();
    let claw1 = robot.claw(1).unwrap().clone();
    // Where a pose sees claw 1's marker centre in a tube, against where the truth does.
    let miss = |pose: &Pose, crept: &Pose, tube: TubeId| {
        let at = sheet().centre(tube).unwrap();
        let px = |p: &Pose| {
            sgloc_geometry::extrinsics::project_claw_marker(&camera(), p, &claw1, &at).unwrap()
        };
        (px(pose) - px(crept)).norm()
    };
    let mut tubes = INSTALL.to_vec();
    for cycle in 1..=2u32 {
        // The head creeps 0.5 mrad a cycle; claw 1 is under a hose.
        let crept = truth_pose(0.0005 * cycle as f64);
        let (moved, mut gait) = every_claw_stepped_on(&tubes, cycle);
        gait.push(GaitEvent {
            kind: GaitEventKind::CycleComplete as u32,
            cycle,
            ..Default::default()
        });
        let sequence = 5 * cycle as u64;
        let seen = jittered(markers(&crept, &moved[1..]), 0.3, 2 + cycle as u64);
        core.frame(&input(sequence, seen.clone(), gait));
        let change = core.snapped(&snapped_at(sequence, &moved[1..])).unwrap();
        assert_eq!(change.reason, ExtrinsicsReason::DynamicUpdate);
        let how = format!(
            "3 snapped claws of 4: the camera's turn, about its centre from {} cycles, RMS",
            cycle + 1
        );
        assert!(change.message.contains(&how), "{}", change.message);
        let three: Vec<AnchoredMarker> = moved[1..]
            .iter()
            .zip(&seen)
            .map(|((claw, tube), (_, corners))| AnchoredMarker {
                claw: robot.claw(*claw).unwrap().clone(),
                claw_mm: sheet().centre(*tube).unwrap(),
                corners_px: *corners,
            })
            .collect();
        let alone = solve_extrinsics(&camera(), 45.0, &three, None)
            .unwrap()
            .camera_from_world;
        let turned = core.current().unwrap().camera_from_world;
        let (turned_px, alone_px) = (
            miss(&turned, &crept, moved[0].1),
            miss(&alone, &crept, moved[0].1),
        );
        assert!(
            turned_px < 0.5 && turned_px < alone_px,
            "cycle {cycle}: claw 1 {turned_px:.2} px off turned, {alone_px:.2} px from three alone"
        );
        tubes = moved;
    }
    // All four seen again: a full solve, the centre free.
    let (moved, mut gait) = every_claw_stepped_on(&tubes, 3);
    gait.push(GaitEvent {
        kind: GaitEventKind::CycleComplete as u32,
        cycle: 3,
        ..Default::default()
    });
    core.frame(&input(
        15,
        jittered(markers(&truth_pose(0.0015), &moved), 0.3, 9),
        gait,
    ));
    let change = core.snapped(&snapped_at(15, &moved)).unwrap();
    assert!(
        change.message.contains("from 4 snapped claws, RMS"),
        "{}",
        change.message
    );
}

#[test]
fn dynamic_update_resolves_from_snapped_claws_only_when_on() {
    for dynamic in [true, false] {
        let mut core = core(dynamic);
        core.set_install(INSTALL.to_vec()).unwrap();
        core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
        // Each leg stepped (frames not shown), and the cycle completed.
        let (moved, mut gait) = every_claw_stepped();
        gait.push(GaitEvent {
            kind: GaitEventKind::CycleComplete as u32,
            cycle: 1,
            ..Default::default()
        });
        let out = core.frame(&input(5, markers(&truth_pose(0.0), &moved), gait));
        assert_eq!(
            out.estimates.events & EVENT_CYCLE_COMPLETE,
            EVENT_CYCLE_COMPLETE
        );
        let change = core.snapped(&snapped_at(5, &moved));
        if dynamic {
            let c = change.unwrap();
            assert_eq!(c.reason, ExtrinsicsReason::DynamicUpdate);
            assert_eq!(c.current.unwrap().version, 2);
        } else {
            assert!(change.is_none());
            assert_eq!(core.current().unwrap().version, 1);
        }
        // Two snapped claws are not enough: the extrinsics stay.
        if dynamic {
            let c = core.snapped(&snapped_at(5, &moved[..2])).unwrap();
            assert_eq!(c.reason, ExtrinsicsReason::Waiting);
            assert_eq!(core.current().unwrap().version, 2);
        }
    }
}

#[test]
fn a_camera_pan_while_standing_is_noticed_and_resolved() {
    let mut core = core(false);
    core.set_install(INSTALL.to_vec()).unwrap();
    core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
    assert!(core
        .frame(&input(1, markers(&truth_pose(0.0), &INSTALL), vec![]))
        .changes
        .is_empty());
    let panned = truth_pose(0.03);
    // Four standing claws all shifted: the frame itself tells the move.
    let out = core.frame(&input(2, markers(&panned, &INSTALL), vec![]));
    assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
    assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
    let got = core.current().unwrap().camera_from_world;
    assert!((got.inverse().translation - panned.inverse().translation).norm() < 1e-3);
    // Back to quiet.
    assert!(core
        .frame(&input(3, markers(&panned, &INSTALL), vec![]))
        .changes
        .is_empty());
    // One claw's marker shifted alone (knocked) is no camera move.
    assert_quiet(
        &mut core,
        4..8,
        &knocked(markers(&panned, &INSTALL), 1, Vector2::new(30.0, 0.0)),
        0b1111,
    );
}

/// The sheet sees a pan the markers cannot (no claw in view): the extrinsics move with the
/// sheet's view at the next frame, and the sheet's own few-mm error along its view (the
/// same in both of its placements) does not come into them. A view within the threshold,
/// and one from before the extrinsics in force, move nothing.
#[test]
fn a_camera_pan_the_sheet_sees_is_resolved_from_it_with_no_marker_in_view() {
    let mut core = core(false);
    core.set_install(INSTALL.to_vec()).unwrap();
    core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
    let installed = core.current().unwrap().camera_from_world;
    // The sheet's placement of the camera: 3 mm off along its view.
    let sheet_error = Pose {
        rotation: Rotation3::identity(),
        translation: Vector3::new(0.4, -0.3, 3.0),
    };
    let fix = |pose: Pose, sequence: u64| SheetFix {
        camera_from_world: sheet_error * pose,
        state: SheetState::Absolute,
        fits: true,
        sequence,
        capture_time_ns: sequence * 10,
    };
    assert_eq!(core.set_sheet(fix(truth_pose(0.0), 0)), Some(0.0));
    // Still: its next view is no move.
    let still = core.set_sheet(fix(truth_pose(0.0), 1)).unwrap();
    assert!(still < 1e-6, "{still} px");
    assert!(core.frame(&input(1, vec![], vec![])).changes.is_empty());
    // Panned, with every marker hidden: only the sheet sees it.
    let panned = truth_pose(0.03);
    let shift = core.set_sheet(fix(panned, 2)).unwrap();
    assert!(shift > 20.0, "{shift} px");
    let out = core.frame(&input(3, vec![], vec![]));
    assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
    assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
    assert!(
        out.changes[0].message.contains("re-solved from the sheet"),
        "{}",
        out.changes[0].message
    );
    let got = core.current().unwrap();
    assert_eq!(got.sequence, 2, "the extrinsics are the sheet's frame's");
    let expected = fix(panned, 2).camera_from_world
        * fix(truth_pose(0.0), 0).camera_from_world.inverse()
        * installed;
    assert!(sheet_shift_px(&camera(), &got.camera_from_world, &expected).unwrap() < 1e-6);
    // The sheet's 3 mm error cancels in the move: the camera lands where the pan put it.
    let off_mm =
        (got.camera_from_world.inverse().translation - panned.inverse().translation).norm();
    assert!(off_mm < 0.2, "{off_mm} mm");
    assert!(sheet_shift_px(&camera(), &got.camera_from_world, &panned).unwrap() < 0.1);
    // A late view from before the pan moves nothing back; the next view of the panned
    // camera agrees.
    assert!(core.set_sheet(fix(truth_pose(0.0), 1)).is_none());
    assert!(core.set_sheet(fix(panned, 4)).unwrap() < 1e-6);
    assert!(core
        .frame(&input(4, markers(&panned, &INSTALL), vec![]))
        .changes
        .is_empty());
    // The markers' watch takes its references from the frame after the sheet's move:
    // quiet on.
    assert_quiet(&mut core, 5..8, &markers(&panned, &INSTALL), 0b1111);
}

/// Every claw steps one column through frames 2-3 while the camera pans 0.03 rad (43 mm at
/// the sheet, more than a tube): no claw stands through the pan, so no marker shows it.
/// Returns the tubes they stand in and the panned camera.
fn step_through_an_unseen_pan(core: &mut ExtrinsicsCore) -> (Vec<(u32, TubeId)>, Pose) {
    let event = |kind: GaitEventKind, claw: u32| GaitEvent {
        kind: kind as u32,
        cycle: 1,
        claw,
        ..Default::default()
    };
    let stepped = moved(&INSTALL, 0, 1);
    let panned = truth_pose(0.03);
    let mut released = input(
        2,
        vec![],
        (1..=4)
            .map(|c| event(GaitEventKind::LegReleased, c))
            .collect(),
    );
    released.anchored_mask = Some(0);
    assert!(core.frame(&released).changes.is_empty());
    let out = core.frame(&input(
        3,
        markers(&panned, &stepped),
        (1..=4)
            .map(|c| event(GaitEventKind::LegAnchored, c))
            .collect(),
    ));
    assert!(
        out.changes.is_empty(),
        "no watch saw the pan: {:?}",
        out.changes
    );
    (stepped, panned)
}

fn absolute_fix(pose: Pose, sequence: u64) -> SheetFix {
    SheetFix {
        camera_from_world: pose,
        state: SheetState::Absolute,
        fits: true,
        sequence,
        capture_time_ns: sequence * 10,
    }
}

/// The sheet's witness of a claw is its view of a frame on which the claw stood in the same
/// tube, with that frame's markers. Its view of a frame before a pan no watch saw verifies
/// no claw placed after it (it would have put each claw where the stale extrinsics do, a
/// tube or two off); its view of the panned camera places every claw in its true tube,
/// where the stale extrinsics do not.
#[test]
fn a_sheet_view_from_before_an_unseen_pan_verifies_no_claw_placed_after_it() {
    let mut core = core(false);
    core.settings.sheet_move_threshold_px = 0.0;
    core.set_install(INSTALL.to_vec()).unwrap();
    let still = truth_pose(0.0);
    core.frame(&input(0, markers(&still, &INSTALL), vec![]));
    core.set_sheet(absolute_fix(still, 0));
    let placed = |out: &FrameOutput| -> Vec<(u32, Point2<f64>, Point2<f64>)> {
        out.estimates
            .claws()
            .iter()
            .filter(|c| c.claw_flags & CLAW_SHEET_PLACED != 0)
            .map(|c| {
                (
                    c.claw,
                    Point2::from(c.position_mm),
                    Point2::from(c.sheet_position_mm),
                )
            })
            .collect()
    };
    // Standing and unmoved: both witnesses on every claw, agreeing.
    let out = core.frame(&input(1, markers(&still, &INSTALL), vec![]));
    assert_eq!(placed(&out).len(), 4);
    assert!(placed(&out)
        .iter()
        .all(|(_, markers, sheet)| (markers - sheet).norm() < 0.1));
    let (stepped, panned) = step_through_an_unseen_pan(&mut core);
    let out = core.frame(&input(4, markers(&panned, &stepped), vec![]));
    for (claw, e) in &out.claws {
        let tube = stepped.iter().find(|(c, _)| c == claw).unwrap().1;
        assert!(
            (e.position_mm - sheet().centre(tube).unwrap()).norm() > 20.0,
            "the stale extrinsics put claw {claw} off its tube"
        );
    }
    assert!(
        placed(&out).is_empty(),
        "no sheet view of a frame since the pan: {:?}",
        placed(&out)
    );
    // The sheet's view of frame 3 comes: each claw in its true tube, the markers' far from it.
    core.set_sheet(absolute_fix(panned, 3));
    let out = core.frame(&input(5, markers(&panned, &stepped), vec![]));
    assert_eq!(placed(&out).len(), 4);
    for (claw, markers, sheet_mm) in placed(&out) {
        let tube = sheet()
            .centre(stepped.iter().find(|(c, _)| *c == claw).unwrap().1)
            .unwrap();
        assert!(
            (sheet_mm - tube).norm() < 0.1,
            "claw {claw}: the sheet {sheet_mm} mm, its tube {tube} mm"
        );
        assert!((markers - tube).norm() > 20.0, "claw {claw}");
    }
    // Claw 1 steps two columns, the camera still: the claws anchored through each frame
    // show it still, so the view of frame 3 places claw 1 in its new tube too.
    let event = |kind: GaitEventKind| GaitEvent {
        kind: kind as u32,
        cycle: 2,
        claw: 1,
        ..Default::default()
    };
    let mut after = stepped.clone();
    after[0].1.col += 2;
    let mut released = input(
        6,
        markers(&panned, &stepped[1..]),
        vec![event(GaitEventKind::LegReleased)],
    );
    released.anchored_mask = Some(0b1110);
    core.frame(&released);
    core.frame(&input(
        7,
        markers(&panned, &after),
        vec![event(GaitEventKind::LegAnchored)],
    ));
    let out = core.frame(&input(8, markers(&panned, &after), vec![]));
    assert_eq!(placed(&out).len(), 4, "{:?}", placed(&out));
    let (_, _, sheet_mm) = placed(&out)[0];
    assert!(
        (sheet_mm - sheet().centre(after[0].1).unwrap()).norm() < 0.1,
        "claw 1 at {sheet_mm} mm"
    );
}

/// The sheet answers frames late: its view of a frame is checked against the extrinsics that
/// stood for that frame, not those in force when it comes. After a pan no marker showed,
/// the claws' update from their stale tubes on frame 5, then the sheet's view of frame 4:
/// the move is seen and taken up, every claw is placed in its true tube, the cycle checked
/// meanwhile is for review, and tubes snapped under the stale extrinsics move nothing back.
#[test]
fn a_late_sheet_view_is_checked_against_the_extrinsics_of_its_own_frame() {
    let mut core = core(true);
    core.set_install(INSTALL.to_vec()).unwrap();
    let still = truth_pose(0.0);
    core.frame(&input(0, markers(&still, &INSTALL), vec![]));
    assert_eq!(core.set_sheet(absolute_fix(still, 0)), Some(0.0));
    let (stepped, panned) = step_through_an_unseen_pan(&mut core);
    core.frame(&input(4, markers(&panned, &stepped), vec![]));
    let complete = GaitEvent {
        kind: GaitEventKind::CycleComplete as u32,
        cycle: 1,
        ..Default::default()
    };
    let out = core.frame(&input(5, markers(&panned, &stepped), vec![complete]));
    // The tubes the snap stage gives under the stale extrinsics, and the update from them.
    let stale: Vec<(u32, TubeId)> = out
        .claws
        .iter()
        .map(|(c, e)| (*c, sheet().snap(&e.position_mm).unwrap().tube))
        .collect();
    assert_ne!(stale, stepped);
    let update = core.snapped(&snapped_at(5, &stale)).unwrap();
    assert_eq!(
        update.reason,
        ExtrinsicsReason::DynamicUpdate,
        "{}",
        update.message
    );
    let shift = core
        .set_sheet(absolute_fix(panned, 4))
        .expect("the view of frame 4 is checked");
    assert!(shift > 20.0, "{shift} px");
    let out = core.frame(&input(6, markers(&panned, &stepped), vec![]));
    assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
    assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
    // Cycle 1 was checked on frame 5, before the sheet's view of the move came: for review.
    assert_eq!(out.reviews.len(), 1, "{:?}", out.reviews);
    assert!(
        out.reviews[0].starts_with("cycles [1]: checked after frame 0"),
        "{}",
        out.reviews[0]
    );
    for (claw, e) in &out.claws {
        let tube = stepped.iter().find(|(c, _)| c == claw).unwrap().1;
        assert!(
            (e.position_mm - sheet().centre(tube).unwrap()).norm() < 1e-3,
            "claw {claw}"
        );
    }
    // The snap stage's answer for a frame estimated before the move was taken up comes
    // late: its tubes are the stale ones, and they move nothing back.
    let before = core.current().unwrap().clone();
    let kept = core.snapped(&snapped_at(5, &stale)).unwrap();
    assert_eq!(kept.reason, ExtrinsicsReason::Waiting);
    assert!(
        kept.message
            .contains("before the camera move seen on frame 4"),
        "{}",
        kept.message
    );
    assert_eq!(core.current().unwrap(), &before);
}

/// A relative placement is one of the lattice's own: taken onto the one nearest the last
/// view, it sees a pan as an absolute one does (the camera turns about its centre). A view
/// whose lattice the camera model does not fit moves nothing, and neither does one whose
/// camera centre is half a pitch from the last (which placement is the camera's is not clear).
#[test]
fn a_relative_sheet_placement_sees_a_pan_on_the_lattice_placement_nearest_the_last() {
    // A symmetry of the sheet's lattice: 60° about claw 1's tube and two steps along it.
    let tube = sheet().centre(INSTALL[0].1).unwrap();
    let step = sheet()
        .tubes()
        .iter()
        .map(|t| t.centre_mm - tube)
        .find(|d| (d.norm() - sheet().pitch_mm()).abs() < 1e-6)
        .unwrap();
    let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_3);
    let about = Vector3::new(tube.x, tube.y, 0.0);
    let symmetry = Pose {
        rotation: turn,
        translation: about - turn * about + Vector3::new(2.0 * step.x, 2.0 * step.y, 0.0),
    };
    let relative = |pose: Pose, sequence: u64, fits: bool| SheetFix {
        camera_from_world: pose * symmetry,
        state: SheetState::Relative,
        fits,
        sequence,
        capture_time_ns: sequence * 10,
    };
    let installed = || {
        let mut core = core(false);
        core.set_install(INSTALL.to_vec()).unwrap();
        core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
        assert_eq!(
            core.set_sheet(relative(truth_pose(0.0), 0, true)),
            Some(0.0)
        );
        core
    };
    let panned = truth_pose(0.03);
    let mut core = installed();
    assert!(
        core.set_sheet(relative(truth_pose(0.0), 1, true)).unwrap() < 1e-6,
        "still"
    );
    assert!(core.set_sheet(relative(panned, 2, true)).unwrap() > 20.0);
    let out = core.frame(&input(3, vec![], vec![]));
    assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
    assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
    let got = core.current().unwrap().camera_from_world;
    assert!((got.inverse().translation - panned.inverse().translation).norm() < 1e-6);
    assert!(sheet_shift_px(&camera(), &got, &panned).unwrap() < 1e-6);
    // No claw is placed from a relative view.
    let out = core.frame(&input(4, markers(&panned, &INSTALL), vec![]));
    assert!(out
        .estimates
        .claws()
        .iter()
        .all(|c| c.claw_flags & CLAW_SHEET_PLACED == 0));

    let mut core = installed();
    assert!(
        core.set_sheet(relative(panned, 1, false)).is_none(),
        "a lattice the camera model does not fit"
    );
    let half_pitch = Pose {
        rotation: Rotation3::identity(),
        translation: Vector3::new(0.5 * sheet().pitch_mm(), 0.0, 0.0),
    } * panned;
    assert!(
        core.set_sheet(relative(half_pitch, 2, true)).is_none(),
        "half a pitch"
    );
    assert!(core.frame(&input(3, vec![], vec![])).changes.is_empty());
}

/// `m` with the first `n` markers moved by `by` px (knocked on their mounts).
fn knocked(
    mut m: Vec<(u32, [Point2<f64>; 4])>,
    n: usize,
    by: Vector2<f64>,
) -> Vec<(u32, [Point2<f64>; 4])> {
    for marker in &mut m[..n] {
        marker.1 = marker.1.map(|p| p + by);
    }
    m
}

/// Frames `sequences` showing `markers`, the claws in `anchored_mask` anchored, change nothing.
fn assert_quiet(
    core: &mut ExtrinsicsCore,
    sequences: std::ops::Range<u64>,
    markers: &[(u32, [Point2<f64>; 4])],
    anchored_mask: u32,
) {
    for seq in sequences {
        let mut frame = input(seq, markers.to_vec(), vec![]);
        frame.anchored_mask = Some(anchored_mask);
        assert!(core.frame(&frame).changes.is_empty(), "frame {seq}");
    }
}

/// A cycle no frame checked leaves no claw in a known tube; a pan after it is still
/// noticed from the claws that stood through it (on the frame itself, three of them
/// shifted), and a claw that lands after it is placed under the new extrinsics.
#[test]
fn a_camera_pan_with_no_tube_known_is_resolved_from_the_claws_that_stood() {
    let mut core = core(true);
    core.set_install(INSTALL.to_vec()).unwrap();
    core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
    let event = |kind: GaitEventKind, cycle: u32, claw: u32| GaitEvent {
        kind: kind as u32,
        cycle,
        claw,
        ..Default::default()
    };
    // Cycle 1: every claw steps four columns; no frame shows them all standing, and no
    // snapped claws come back, so no tube is known.
    let stepped: Vec<(u32, TubeId)> = INSTALL
        .iter()
        .map(|(c, t)| {
            (
                *c,
                TubeId {
                    row: t.row,
                    col: t.col + 4,
                },
            )
        })
        .collect();
    let mut seq = 1;
    for (i, (claw, _)) in stepped.iter().enumerate() {
        let mut gait = vec![
            event(GaitEventKind::LegReleased, 1, *claw),
            event(GaitEventKind::LegAnchored, 1, *claw),
        ];
        if i == 0 {
            gait.insert(0, event(GaitEventKind::CycleStarted, 1, 0));
        }
        let tubes: Vec<(u32, TubeId)> = INSTALL
            .iter()
            .zip(&stepped)
            .enumerate()
            .map(|(j, (old, new))| if j <= i { *new } else { *old })
            .collect();
        core.frame(&input(seq, markers(&truth_pose(0.0), &tubes), gait));
        seq += 1;
    }
    // The claws stand still for two frames (a newly anchored claw is referenced once settled).
    for _ in 0..SETTLED_FRAMES {
        core.frame(&input(seq, markers(&truth_pose(0.0), &stepped), vec![]));
        seq += 1;
    }
    assert_eq!(core.known_tubes().count(), 0);
    // Claw 1 is released as the camera pans, and lands again two frames later.
    let panned = truth_pose(0.03);
    let release = event(GaitEventKind::LegReleased, 2, 1);
    let mut frame = input(
        seq,
        markers(&panned, &stepped[1..]),
        vec![event(GaitEventKind::CycleStarted, 2, 0), release],
    );
    frame.anchored_mask = Some(0b1110);
    let out = core.frame(&frame);
    assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
    assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
    assert!(
        out.changes[0].message.contains("[2, 3, 4]"),
        "{}",
        out.changes[0].message
    );
    let got = core.current().unwrap().camera_from_world;
    assert!((got.inverse().translation - panned.inverse().translation).norm() < 1e-3);
    let landed = (
        1,
        TubeId {
            row: stepped[0].1.row,
            col: stepped[0].1.col + 4,
        },
    );
    let mut after: Vec<(u32, TubeId)> = vec![landed];
    after.extend_from_slice(&stepped[1..]);
    let out = core.frame(&input(
        seq + 1,
        markers(&panned, &after),
        vec![event(GaitEventKind::LegAnchored, 2, 1)],
    ));
    assert!(out.changes.is_empty(), "{:?}", out.changes);
    // Every claw, the one that landed too, is where it stands.
    let out = core.frame(&input(seq + 2, markers(&panned, &after), vec![]));
    assert!(out.changes.is_empty(), "{:?}", out.changes);
    for (claw, e) in &out.claws {
        let tube = after.iter().find(|(c, _)| c == claw).unwrap().1;
        assert!(
            (e.position_mm - sheet().centre(tube).unwrap()).norm() < 1e-3,
            "claw {claw}"
        );
    }
}

/// With a leg swinging in every frame, as few as two claws stand through a pan: the
/// camera's turn follows from their corners alone.
#[test]
fn a_pan_seen_by_two_standing_claws_is_taken_as_a_turn() {
    let mut core = core(false);
    core.set_install(INSTALL.to_vec()).unwrap();
    core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
    let released = |claw| GaitEvent {
        kind: GaitEventKind::LegReleased as u32,
        cycle: 1,
        claw,
        ..Default::default()
    };
    let mut frame = input(
        1,
        markers(&truth_pose(0.0), &INSTALL[2..]),
        vec![released(1), released(2)],
    );
    frame.anchored_mask = Some(0b1100);
    core.frame(&frame);
    let panned = truth_pose(-0.04);
    for seq in 2..4 {
        // The body moved on meanwhile: the standing legs turned their markers.
        let mut frame = input(seq, markers_turned(&panned, &INSTALL[2..], 0.1), vec![]);
        frame.anchored_mask = Some(0b1100);
        let out = core.frame(&frame);
        assert_eq!(
            out.changes.len(),
            (seq == 3) as usize,
            "frame {seq}: {:?}",
            out.changes
        );
    }
    assert_eq!(
        core.current().unwrap().reason,
        ExtrinsicsReason::CameraMoved
    );
    let got = core.current().unwrap().camera_from_world;
    assert!((got.inverse().translation - panned.inverse().translation).norm() < 1e-3);
    assert!((got.rotation.matrix() - panned.rotation.matrix()).norm() < 1e-6);
    // Of two standing claws, one marker knocked is no camera move.
    assert_quiet(
        &mut core,
        4..8,
        &knocked(
            markers_turned(&panned, &INSTALL[2..], 0.1),
            1,
            Vector2::new(0.0, 25.0),
        ),
        0b1100,
    );
}

/// With one leg swinging per frame a claw stands only a few frames: at a pan, the claws
/// may all have landed too lately to be referenced. Three or more anchored through the
/// two frames around it, all jumping at once, tell it; two jumping are no camera move.
#[test]
fn a_pan_just_after_every_claw_landed_is_told_by_their_jump() {
    let (stepped, landing) = every_claw_stepped();
    let landed = |c: &mut ExtrinsicsCore| {
        c.set_install(INSTALL.to_vec()).unwrap();
        c.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
        assert!(c
            .frame(&input(
                1,
                markers(&truth_pose(0.0), &stepped),
                landing.clone()
            ))
            .changes
            .is_empty());
    };

    let mut c = core(false);
    landed(&mut c);
    let panned = truth_pose(0.03);
    let out = c.frame(&input(2, markers(&panned, &stepped), vec![]));
    assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
    assert_eq!(out.changes[0].reason, ExtrinsicsReason::CameraMoved);
    assert!(
        out.changes[0].message.contains("[1, 2, 3, 4]"),
        "{}",
        out.changes[0].message
    );
    let got = c.current().unwrap().camera_from_world;
    assert!((got.inverse().translation - panned.inverse().translation).norm() < 1e-3);
    let out = c.frame(&input(3, markers(&panned, &stepped), vec![]));
    assert!(out.changes.is_empty(), "{:?}", out.changes);
    for (claw, e) in &out.claws {
        let tube = stepped.iter().find(|(c, _)| c == claw).unwrap().1;
        assert!(
            (e.position_mm - sheet().centre(tube).unwrap()).norm() < 1e-3,
            "claw {claw}"
        );
    }

    // A turn about the ray to claw 4's marker (a pan about the sheet's normal turns the
    // image about a point) leaves it in place, and claw 1 beside it shifts under the
    // threshold: the others' jumps and the turn that fits all four still tell the move.
    let mut c = core(false);
    landed(&mut c);
    let before = truth_pose(0.0);
    let seen_before = markers(&before, &stepped);
    let axis = camera()
        .back_project(&marker_centre_px(&seen_before[3].1))
        .unwrap();
    let turn = Rotation3::from_axis_angle(&nalgebra::Unit::new_normalize(axis), 0.03);
    let panned = Pose {
        rotation: turn * before.rotation,
        translation: turn * before.translation,
    };
    let seen_after = markers(&panned, &stepped);
    let shift = |i: usize| {
        (marker_centre_px(&seen_after[i].1) - marker_centre_px(&seen_before[i].1)).norm()
    };
    assert!(
        shift(3) < 0.1 && shift(0) < 4.0 && shift(1) > 4.0 && shift(2) > 4.0,
        "{:?}",
        (0..4).map(shift).collect::<Vec<_>>()
    );
    let out = c.frame(&input(2, seen_after, vec![]));
    assert_eq!(out.changes.len(), 1, "{:?}", out.changes);
    assert!(
        out.changes[0].message.contains("[1, 2, 3, 4]"),
        "{}",
        out.changes[0].message
    );
    let got = c.current().unwrap().camera_from_world;
    assert!((got.rotation.matrix() - panned.rotation.matrix()).norm() < 1e-6);

    // Two markers jumping (the others still) are no camera move, and fit no turn.
    let mut c = core(false);
    landed(&mut c);
    assert_quiet(
        &mut c,
        2..6,
        &knocked(
            markers(&truth_pose(0.0), &stepped),
            2,
            Vector2::new(30.0, 0.0),
        ),
        0b1111,
    );
}

#[test]
fn an_install_entry_is_dropped_when_the_robot_moves_first() {
    let mut core = core(true);
    core.set_install(INSTALL.to_vec()).unwrap();
    let started = GaitEvent {
        kind: GaitEventKind::CycleStarted as u32,
        cycle: 1,
        ..Default::default()
    };
    let out = core.frame(&input(
        0,
        markers(&truth_pose(0.0), &INSTALL[..2]),
        vec![started],
    ));
    assert!(
        out.changes.iter().any(|c| c.message.contains("dropped")),
        "{:?}",
        out.changes
    );
    assert!(!core.install_pending());
    // Markers seen later are not taken for the old entry.
    assert!(core
        .frame(&input(1, markers(&truth_pose(0.0), &INSTALL), vec![]))
        .changes
        .is_empty());
    assert!(core.current().is_none());
}

#[test]
fn a_released_claw_leaves_its_tube_and_state_round_trips() {
    let mut core = core(true);
    core.set_install(INSTALL.to_vec()).unwrap();
    core.frame(&input(0, markers(&truth_pose(0.0), &INSTALL), vec![]));
    let release = GaitEvent {
        kind: GaitEventKind::LegReleased as u32,
        cycle: 1,
        claw: 2,
        ..Default::default()
    };
    core.frame(&input(
        1,
        markers(&truth_pose(0.0), &INSTALL),
        vec![release],
    ));
    assert_eq!(
        core.known_tubes().map(|k| k.claw).collect::<Vec<_>>(),
        vec![1, 3, 4]
    );
    let saved = core.save().unwrap();
    let mut other = self::core(true);
    other.resume(&saved);
    assert_eq!(other.current().unwrap().version, 1);
    assert_eq!(other.current().unwrap().reason, ExtrinsicsReason::Resumed);
    assert_eq!(
        other.known_tubes().count(),
        0,
        "tubes are not taken up over a restart"
    );
    // The robot stepped while the stage was down: its markers shifted by four columns is
    // not a camera move to the resumed stage.
    let stepped: Vec<(u32, TubeId)> = INSTALL
        .iter()
        .map(|(c, t)| {
            (
                *c,
                TubeId {
                    row: t.row,
                    col: t.col + 4,
                },
            )
        })
        .collect();
    for seq in 2..6 {
        let out = other.frame(&input(seq, markers(&truth_pose(0.0), &stepped), vec![]));
        assert!(out.changes.is_empty(), "frame {seq}: {:?}", out.changes);
    }
    assert_eq!(other.current().unwrap().version, 1);
    let json = serde_json::to_string(&saved).unwrap();
    let back = serde_json::from_str::<SavedState>(&json).unwrap();
    let tubes = |s: &SavedState| {
        s.known
            .iter()
            .map(|k| (k.claw, k.row, k.col))
            .collect::<Vec<_>>()
    };
    assert_eq!(
        (back.version, tubes(&back), back.install.is_none()),
        (saved.version, tubes(&saved), true)
    );
    assert!(back
        .tvec_mm
        .iter()
        .zip(&saved.tvec_mm)
        .all(|(a, b)| (a - b).abs() < 1e-9));
}

/// Flags of `claw` in a frame's estimates.
fn flags_of(out: &FrameOutput, claw: u32) -> u32 {
    out.estimates
        .claws()
        .iter()
        .find(|o| o.claw == claw)
        .map_or(0, |o| o.claw_flags)
}

/// Where a frame's estimates put `claw`, off the centre of `tube`, mm.
fn off_tube_mm(out: &FrameOutput, claw: u32, tube: TubeId) -> f64 {
    let (_, e) = out.claws.iter().find(|(c, _)| *c == claw).unwrap();
    (e.position_mm - sheet().centre(tube).unwrap()).norm()
}

/// A marker plate knocked on a standing claw (its claw puts itself 8.6 mm off the tube it
/// stands in, the others sit on theirs) is learned on that frame; the claw's estimates are
/// then taken through the offset, turning with the marker, wherever it steps, flagged for
/// review, until its marker is seen back on its axis. With the watch off, nothing is learned.
#[test]
fn a_marker_knocked_on_a_standing_claw_is_learned_and_taken_off_its_estimates() {
    let pose = truth_pose(0.0);
    let by = Vector2::new(5.0, 7.0);
    for limit in [3.0, 0.0] {
        let mut core = core(true);
        core.settings.marker_offset_mm = limit;
        core.set_install(INSTALL.to_vec()).unwrap();
        core.frame(&input(0, markers(&pose, &INSTALL), vec![]));
        let knocked = markers_off(&pose, &INSTALL, 0.0, Some((2, by)));
        let out = core.frame(&input(1, knocked.clone(), vec![]));
        if limit == 0.0 {
            assert!(core.marker_offsets().is_empty());
            assert!((off_tube_mm(&out, 2, INSTALL[1].1) - by.norm()).abs() < 0.05);
            assert_eq!(flags_of(&out, 2) & CLAW_MARKER_OFFSET, 0);
            assert!(out.reviews.is_empty(), "{:?}", out.reviews);
            continue;
        }
        assert!(
            out.reviews.len() == 1
                && out.reviews[0].contains("claw 2's marker is off its claw")
                && out.reviews[0].contains("8.6 mm"),
            "{:?}",
            out.reviews
        );
        assert!(off_tube_mm(&out, 2, INSTALL[1].1) < 0.05);
        assert_eq!(flags_of(&out, 2) & CLAW_MARKER_OFFSET, CLAW_MARKER_OFFSET);
        for claw in [1, 3, 4] {
            assert_eq!(flags_of(&out, claw) & CLAW_MARKER_OFFSET, 0, "claw {claw}");
        }
        // The next frames say nothing new.
        let out = core.frame(&input(2, knocked.clone(), vec![]));
        assert!(out.reviews.is_empty(), "{:?}", out.reviews);
        // Every claw steps on four columns, its leg turned 0.2 rad: the knocked claw is
        // estimated at its new tube, through its offset turned with its marker.
        let (moved, mut gait) = every_claw_stepped();
        gait.push(GaitEvent {
            kind: GaitEventKind::CycleComplete as u32,
            cycle: 1,
            ..Default::default()
        });
        let out = core.frame(&input(
            9,
            markers_off(&pose, &moved, 0.2, Some((2, by))),
            gait,
        ));
        assert!(out.reviews.is_empty(), "{:?}", out.reviews);
        assert!(off_tube_mm(&out, 2, moved[1].1) < 0.05);
        assert_eq!(flags_of(&out, 2) & CLAW_MARKER_OFFSET, CLAW_MARKER_OFFSET);
        // Its marker does not pull the camera: the update leaves the flagged claw out.
        let mut snapped = snapped_at(9, &moved);
        snapped.claws[1].claw_flags |= CLAW_MARKER_OFFSET | sgloc_msgs::CLAW_NEEDS_REVIEW;
        let c = core.snapped(&snapped).unwrap();
        assert_eq!(c.reason, ExtrinsicsReason::DynamicUpdate);
        let got = c.current.unwrap().camera_from_world;
        assert!((got.inverse().translation - pose.inverse().translation).norm() < 1e-3);
        // Standing in its known tube, the marker is seen back on its axis: forgotten.
        let out = core.frame(&input(10, markers_turned(&pose, &moved, 0.2), vec![]));
        assert!(
            out.reviews.len() == 1
                && out.reviews[0].contains("claw 2's marker is back on its claw"),
            "{:?}",
            out.reviews
        );
        assert!(core.marker_offsets().is_empty());
        assert!(off_tube_mm(&out, 2, moved[1].1) < 0.05);
        assert_eq!(flags_of(&out, 2) & CLAW_MARKER_OFFSET, 0);
    }
}

/// A claw with an offset that lands where, through it, it sits on no tube's centre (its plate
/// was set right while it swung) drops the offset and is estimated from its marker again.
#[test]
fn an_offset_that_puts_a_landed_claw_off_every_tube_is_dropped() {
    let pose = truth_pose(0.0);
    let mut core = core(true);
    core.set_install(INSTALL.to_vec()).unwrap();
    core.frame(&input(0, markers(&pose, &INSTALL), vec![]));
    core.frame(&input(
        1,
        markers_off(&pose, &INSTALL, 0.0, Some((3, Vector2::new(-6.0, 2.0)))),
        vec![],
    ));
    assert_eq!(core.marker_offsets().len(), 1);
    let (moved, gait) = every_claw_stepped();
    let out = core.frame(&input(5, markers(&pose, &moved), gait));
    assert!(
        out.reviews.len() == 1 && out.reviews[0].contains("claw 3 landed 6.3 mm"),
        "{:?}",
        out.reviews
    );
    assert!(core.marker_offsets().is_empty());
    assert!(off_tube_mm(&out, 3, moved[2].1) < 0.05);
    assert_eq!(flags_of(&out, 3) & CLAW_MARKER_OFFSET, 0);
}

/// What is not a marker off its claw teaches nothing: every claw off its tube alike (the
/// camera crept, under the move watch's threshold), two of four claws off, a claw off by more
/// than a pitch (said once: its known tube is in doubt), a frame without the controller's
/// joint state.
#[test]
fn only_a_minority_of_standing_claws_off_their_tubes_is_a_marker_off_its_claw() {
    let pose = truth_pose(0.0);
    let off_by = |knocked: &[(u32, Vector2<f64>)]| {
        INSTALL
            .iter()
            .flat_map(|(claw, tube)| {
                let by = knocked
                    .iter()
                    .find(|(k, _)| k == claw)
                    .map(|(_, by)| (*claw, *by));
                markers_off(&pose, &[(*claw, *tube)], 0.0, by)
            })
            .collect::<Vec<_>>()
    };
    let by = Vector2::new(3.5, 0.0);
    /// (case, each knocked claw and its offset, whether the frames have the joint state)
    type Case = (&'static str, Vec<(u32, Vector2<f64>)>, bool);
    let cases: [Case; 4] = [
        ("all four", (1..=4).map(|c| (c, by)).collect(), true),
        ("two of four", vec![(1, by), (3, by * 1.5)], true),
        (
            "more than a pitch",
            vec![(4, Vector2::new(0.0, 30.0))],
            true,
        ),
        ("no joint state", vec![(2, Vector2::new(6.0, 0.0))], false),
    ];
    for (case, knocked, joints) in cases {
        let mut core = core(true);
        core.set_install(INSTALL.to_vec()).unwrap();
        core.frame(&input(0, markers(&pose, &INSTALL), vec![]));
        let seen = off_by(&knocked);
        let mut said = Vec::new();
        for seq in 1..=4 {
            let mut frame = input(seq, seen.clone(), vec![]);
            if !joints {
                frame.anchored_mask = None;
            }
            let out = core.frame(&frame);
            assert!(
                out.changes.is_empty(),
                "{case}: frame {seq}: {:?}",
                out.changes
            );
            said.extend(out.reviews);
        }
        assert!(core.marker_offsets().is_empty(), "{case}");
        if case == "more than a pitch" {
            assert!(
                said.len() == 1 && said[0].contains("more than a pitch"),
                "{case}: {said:?}"
            );
        } else {
            assert!(said.is_empty(), "{case}: {said:?}");
        }
    }
}
