//! `sgloc report RUN`: the session's report, in `<run>/report/`, from what the run recorded
//! (`positions.jsonl`, `tube_sheet.csv`, and `summary.json` on a simulated source):
//!
//! - `map.png`: the whole tube sheet seen from below, every tube by category, the path, the
//!   robot's last position; `map_detail.png`: the same around the path, with the cycles.
//! - `cycles.csv`: a line per completed crawl cycle (claws' tubes and flags, body, guides).
//! - `guide_tubes.csv`: the tubes the probe guides faced, one line per guide and cycle
//!   (`row,column,cycle,guide,time_utc,flags,tube,status`), what a tube-list tool reads.
//!
//! Both CSVs are typed records (`sgloc_domain::report_records`), read back by the same types.
//! - `index.html`: one page with the figures, the maps and the table.

use anyhow::{bail, Context as _, Result};
use opencv::core::{Mat, Point, Scalar, CV_8UC3};
use opencv::{imgcodecs, imgproc};
use sgloc_domain::positions::{Position, Review, Tube, POSITIONS_FILE};
use sgloc_domain::report_records::{
    write_cycles, write_guide_tubes, CycleBody, CycleClaw, CycleRow, GuideTubeRow, CYCLES_FILE,
    GUIDE_TUBES_FILE,
};
use sgloc_domain::sheet_map::{
    from_below, read_sheet_csv, Category, SheetMap, CLAW_RGB, GUIDE_RGB, PATH_RGB, SHEET_FILE,
};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

pub const REPORT_DIR: &str = "report";

/// What `write` produced.
pub struct Written {
    pub dir: PathBuf,
    pub cycles: usize,
}

pub fn write(run_dir: &Path) -> Result<Written> {
    let record_path = run_dir.join(POSITIONS_FILE);
    if !record_path.is_file() {
        bail!(
            "{}: no inspection record here (a run directory holds {POSITIONS_FILE})",
            run_dir.display()
        );
    }
    let records = Position::read(&record_path)?;
    let (sheet, names) = read_sheet_csv(&run_dir.join(SHEET_FILE))?;
    let mut map = SheetMap::named(&sheet, names);
    for r in &records {
        map.add(r);
    }
    let out = run_dir.join(REPORT_DIR);
    std::fs::create_dir_all(&out).with_context(|| format!("cannot create {}", out.display()))?;
    let run_id = run_dir
        .file_name()
        .map_or_else(String::new, |n| n.to_string_lossy().into_owned());

    let whole = whole_view(&map);
    save_png(
        &draw(
            &map,
            &whole,
            &format!("{run_id}: the tube sheet seen from below"),
            false,
        )?,
        &out.join("map.png"),
    )?;
    if let Some(detail) = detail_view(&map) {
        save_png(
            &draw(
                &map,
                &detail,
                &format!("{run_id}: the robot's path, cycle by cycle"),
                true,
            )?,
            &out.join("map_detail.png"),
        )?;
    }
    write_file(
        &out.join(CYCLES_FILE),
        &write_cycles(&cycles_rows(&records, &map)),
    )?;
    write_file(
        &out.join(GUIDE_TUBES_FILE),
        &write_guide_tubes(&guide_rows(&records, &map)),
    )?;
    // Only a simulated source is scored; a summary this sgloc cannot read is said so and left
    // out, the inspection record's report still written.
    let summary_path = run_dir.join(sgloc_score::SUMMARY_FILE);
    let summary = summary_path
        .exists()
        .then(|| sgloc_score::Summary::read(&summary_path))
        .and_then(|read| {
            read.map_err(|e| eprintln!("sgloc report: {e:#}; the report leaves the score out"))
                .ok()
        });
    write_file(
        &out.join("index.html"),
        &html(
            &run_id,
            &records,
            &map,
            summary.as_ref(),
            out.join("map_detail.png").exists(),
        ),
    )?;
    Ok(Written {
        dir: out,
        cycles: records.len(),
    })
}

fn write_file(path: &Path, text: &str) -> Result<()> {
    std::fs::write(path, text).with_context(|| format!("cannot write {}", path.display()))
}

fn save_png(img: &Mat, path: &Path) -> Result<()> {
    let params: opencv::core::Vector<i32> = [imgcodecs::IMWRITE_PNG_COMPRESSION, 9]
        .into_iter()
        .collect();
    if !imgcodecs::imwrite(path, img, &params)? {
        bail!("cannot write {}", path.display());
    }
    Ok(())
}

/// A part of the map (map coordinates, mm) at a scale.
struct View {
    u: (f64, f64),
    v: (f64, f64),
    px_per_mm: f64,
}

const MARGIN_PX: i32 = 70;
const HEADER_PX: i32 = 150;

impl View {
    fn size(&self) -> (i32, i32) {
        let w = ((self.u.1 - self.u.0) * self.px_per_mm).ceil() as i32 + 2 * MARGIN_PX;
        let h = ((self.v.1 - self.v.0) * self.px_per_mm).ceil() as i32 + MARGIN_PX + HEADER_PX;
        (w, h)
    }

    /// A sheet point's pixel.
    fn px(&self, sheet_mm: [f64; 2]) -> Point {
        let [u, v] = from_below(sheet_mm[0], sheet_mm[1]);
        Point::new(
            (MARGIN_PX as f64 + (u - self.u.0) * self.px_per_mm).round() as i32,
            (HEADER_PX as f64 + (self.v.1 - v) * self.px_per_mm).round() as i32,
        )
    }

    fn contains(&self, sheet_mm: [f64; 2]) -> bool {
        let [u, v] = from_below(sheet_mm[0], sheet_mm[1]);
        (self.u.0..=self.u.1).contains(&u) && (self.v.0..=self.v.1).contains(&v)
    }
}

fn bounds(points: impl Iterator<Item = [f64; 2]>, pad_mm: f64) -> Option<((f64, f64), (f64, f64))> {
    let mut u = (f64::INFINITY, f64::NEG_INFINITY);
    let mut v = (f64::INFINITY, f64::NEG_INFINITY);
    for p in points {
        let [a, b] = from_below(p[0], p[1]);
        u = (u.0.min(a), u.1.max(a));
        v = (v.0.min(b), v.1.max(b));
    }
    u.0.is_finite()
        .then_some(((u.0 - pad_mm, u.1 + pad_mm), (v.0 - pad_mm, v.1 + pad_mm)))
}

fn whole_view(map: &SheetMap) -> View {
    let (u, v) =
        bounds(map.tubes.iter().map(|t| t.1), map.pitch_mm).unwrap_or(((0.0, 1.0), (0.0, 1.0)));
    // About 1,600 px across a Hualong One sheet: every tube a dot of its own.
    let px_per_mm = (1600.0 / (u.1 - u.0).max(v.1 - v.0)).clamp(0.05, 2.0);
    View { u, v, px_per_mm }
}

/// Around the path and every tube a claw or guide touched.
fn detail_view(map: &SheetMap) -> Option<View> {
    let touched = map
        .tubes
        .iter()
        .filter(|(t, _, p)| map.category(t, *p) > Category::Plugged)
        .map(|t| t.1);
    let (u, v) = bounds(
        touched.chain(map.path_mm.iter().copied()),
        4.0 * map.pitch_mm,
    )?;
    let px_per_mm = (1600.0 / (u.1 - u.0).max(v.1 - v.0)).clamp(0.2, 4.0);
    Some(View { u, v, px_per_mm })
}

fn bgr(c: [u8; 3]) -> Scalar {
    Scalar::new(f64::from(c[2]), f64::from(c[1]), f64::from(c[0]), 0.0)
}

fn text(
    img: &mut Mat,
    s: &str,
    at: Point,
    scale: f64,
    colour: Scalar,
    thickness: i32,
) -> Result<()> {
    imgproc::put_text(
        img,
        s,
        at,
        imgproc::FONT_HERSHEY_SIMPLEX,
        scale,
        colour,
        thickness,
        imgproc::LINE_AA,
        false,
    )?;
    Ok(())
}

fn draw(map: &SheetMap, view: &View, title: &str, detail: bool) -> Result<Mat> {
    let (w, h) = view.size();
    let mut img = Mat::new_rows_cols_with_default(h, w, CV_8UC3, Scalar::all(255.0))?;
    let r = ((0.42 * map.pitch_mm * view.px_per_mm).round() as i32).max(1);
    let black = Scalar::all(30.0);
    for (tube, centre, plugged) in &map.tubes {
        if view.contains(*centre) {
            let c = map.category(tube, *plugged);
            imgproc::circle(
                &mut img,
                view.px(*centre),
                r,
                bgr(c.rgb()),
                imgproc::FILLED,
                imgproc::LINE_AA,
                0,
            )?;
        }
    }
    // Rows labelled on the right margin, columns below, as densely as the labels fit.
    let steps = [1, 2, 5, 10, 20, 50];
    let fits = |spacing_mm: f64, min_px: f64| {
        steps
            .into_iter()
            .find(|n| f64::from(*n) * spacing_mm * view.px_per_mm >= min_px)
            .unwrap_or(100)
    };
    let every_row = fits(map.pitch_mm, 18.0);
    let every_col = fits(map.column_spacing_mm(), 44.0);
    // Labelled in the plant's numbering (a row on each leg where the plant names legs).
    let mut rows: std::collections::BTreeMap<(i32, String), (f64, usize)> = Default::default();
    let mut cols: std::collections::BTreeMap<i32, (f64, usize)> = Default::default();
    for (tube, centre, _) in map.tubes.iter().filter(|t| view.contains(t.1)) {
        let Some(plant) = map.names.plant(sgloc_geometry::TubeId {
            row: tube[0],
            col: tube[1],
        }) else {
            continue;
        };
        let (row, col) = (&plant.row, &plant.col);
        let p = view.px(*centre);
        if row.rem_euclid(every_row) == 0 {
            let e = rows.entry((*row, plant.leg.clone())).or_default();
            *e = (e.0 + f64::from(p.y), e.1 + 1);
        }
        if col.rem_euclid(every_col) == 0 {
            let e = cols.entry(*col).or_default();
            *e = (e.0 + f64::from(p.x), e.1 + 1);
        }
    }
    let label_scale = if detail { 0.45 } else { 0.4 };
    for ((row, leg), (sum, n)) in rows {
        let y = (sum / n as f64).round() as i32 + 4;
        text(
            &mut img,
            &if leg.is_empty() {
                format!("R{row}")
            } else {
                format!("R{row} {leg}")
            },
            Point::new(w - MARGIN_PX + 6, y),
            label_scale,
            black,
            1,
        )?;
    }
    for (col, (sum, n)) in cols {
        let x = (sum / n as f64).round() as i32 - 12;
        text(
            &mut img,
            &format!("C{col}"),
            Point::new(x, h - MARGIN_PX + 22),
            label_scale,
            black,
            1,
        )?;
    }
    // The path, the body at each cycle, and where the robot stands last.
    let path: opencv::core::Vector<Point> = map.path_mm.iter().map(|p| view.px(*p)).collect();
    if path.len() >= 2 {
        let strips: opencv::core::Vector<opencv::core::Vector<Point>> =
            std::iter::once(path.clone()).collect();
        imgproc::polylines(
            &mut img,
            &strips,
            false,
            bgr(PATH_RGB),
            if detail { 3 } else { 2 },
            imgproc::LINE_AA,
            0,
        )?;
    }
    if detail {
        for (i, p) in path.iter().enumerate() {
            imgproc::circle(
                &mut img,
                p,
                4,
                bgr(PATH_RGB),
                imgproc::FILLED,
                imgproc::LINE_AA,
                0,
            )?;
            if i == 0 || (i + 1) % 5 == 0 || i + 1 == path.len() {
                text(
                    &mut img,
                    &format!("{}", i + 1),
                    p + Point::new(6, -6),
                    0.55,
                    black,
                    2,
                )?;
            }
        }
    }
    if let Some(last) = &map.last {
        for c in &last.claws {
            if let Some(centre) = c.tube.and_then(|t| map.centre(&t)) {
                imgproc::circle(
                    &mut img,
                    view.px(centre),
                    r + 3,
                    bgr(CLAW_RGB),
                    2,
                    imgproc::LINE_AA,
                    0,
                )?;
            }
        }
        for g in last.guide_tubes.iter().flatten() {
            if let Some(centre) = map.centre(g) {
                imgproc::circle(
                    &mut img,
                    view.px(centre),
                    r + 3,
                    bgr(GUIDE_RGB),
                    2,
                    imgproc::LINE_AA,
                    0,
                )?;
            }
        }
    }
    // The header: title, the convention, the legend with each category's count.
    text(&mut img, title, Point::new(MARGIN_PX, 30), 0.7, black, 2)?;
    let convention = format!(
        "seen from below: the sheet's +x to the left, +y up; {} cycles; rows labelled every {every_row}, columns every {every_col}",
        map.cycles
    );
    text(
        &mut img,
        &convention,
        Point::new(MARGIN_PX, 55),
        0.5,
        black,
        1,
    )?;
    let mut x = MARGIN_PX;
    let mut y = 85;
    for c in Category::ALL {
        let item = format!("{} ({})", c.label(), map.count(c));
        imgproc::circle(
            &mut img,
            Point::new(x + 8, y - 5),
            8,
            bgr(c.rgb()),
            imgproc::FILLED,
            imgproc::LINE_AA,
            0,
        )?;
        text(&mut img, &item, Point::new(x + 22, y), 0.5, black, 1)?;
        x += 22 + 9 * item.len() as i32 + 24;
        if x > w - 300 {
            x = MARGIN_PX;
            y += 26;
        }
    }
    let (x, y) = (MARGIN_PX, y + 30);
    imgproc::line(
        &mut img,
        Point::new(x, y - 5),
        Point::new(x + 18, y - 5),
        bgr(PATH_RGB),
        3,
        imgproc::LINE_AA,
        0,
    )?;
    text(
        &mut img,
        "path (body centre at each cycle)",
        Point::new(x + 24, y),
        0.5,
        black,
        1,
    )?;
    imgproc::circle(
        &mut img,
        Point::new(x + 330, y - 5),
        8,
        bgr(CLAW_RGB),
        2,
        imgproc::LINE_AA,
        0,
    )?;
    text(&mut img, "claws now", Point::new(x + 344, y), 0.5, black, 1)?;
    imgproc::circle(
        &mut img,
        Point::new(x + 450, y - 5),
        8,
        bgr(GUIDE_RGB),
        2,
        imgproc::LINE_AA,
        0,
    )?;
    text(
        &mut img,
        "probe guides now",
        Point::new(x + 464, y),
        0.5,
        black,
        1,
    )?;
    Ok(img)
}

/// The tube as the plant writes it (`R41C67`, `R3C60 HL`), or empty.
fn tube_name(map: &SheetMap, t: Option<Tube>) -> String {
    t.map_or_else(String::new, |t| map.label(&t))
}

/// UTC, to the millisecond (ISO 8601).
pub fn utc(time_ns: u64) -> String {
    let secs = (time_ns / 1_000_000_000) as i64;
    let ms = (time_ns / 1_000_000) % 1000;
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (H. Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{ms:03}Z",
        rem / 3600,
        rem / 60 % 60,
        rem % 60
    )
}

/// A cycle no frame showed (its claws `no_check`).
fn unseen(p: &Position) -> bool {
    p.claws.iter().any(|c| c.review.contains(&Review::NoCheck))
}

/// The review flags of a cycle (any claw's) and what the pose lacked.
fn cycle_flags(p: &Position) -> Vec<String> {
    let mut flags: Vec<String> = Vec::new();
    let mut add = |flag: &str| {
        if !flags.iter().any(|f| f == flag) {
            flags.push(flag.to_owned());
        }
    };
    for c in &p.claws {
        for r in &c.review {
            add(r.name());
        }
        if c.anchored == Some(false) {
            add("not_anchored");
        }
    }
    if !p.kinematics && !unseen(p) {
        add("no_kinematics");
    }
    if p.body.is_none() {
        flags.push("no_pose".into());
    }
    if !p.arm_inside_field {
        flags.push("arm_outside_field".into());
    }
    if p.verified == "disagree" {
        flags.push("sheet_disagrees".into());
    }
    flags
}

/// The second witness of a cycle, as a person reads it.
fn witness(p: &Position, map: &SheetMap) -> String {
    match p.verified.as_str() {
        "disagree" => {
            let claws: Vec<String> = p
                .claws
                .iter()
                .filter(|c| p.disagreeing.contains(&c.claw))
                .map(|c| {
                    format!(
                        "claw {}: the sheet sees {}",
                        c.claw,
                        tube_name(map, c.sheet_tube)
                    )
                })
                .collect();
            format!("DISAGREES ({})", claws.join("; "))
        }
        other => other.to_owned(),
    }
}

fn cycles_rows(records: &[Position], map: &SheetMap) -> Vec<CycleRow> {
    records
        .iter()
        .map(|p| CycleRow {
            cycle: p.cycle,
            frame: p.sequence,
            time_utc: utc(p.time_ns),
            body: p.body.map(|b| CycleBody {
                x_mm: b.x_mm,
                y_mm: b.y_mm,
                heading_deg: b.heading_rad.to_degrees(),
            }),
            pose_source: p.pose_source.clone(),
            check: p.check.clone(),
            claws: p
                .claws
                .iter()
                .map(|c| {
                    Some(CycleClaw {
                        tube: tube_name(map, c.tube),
                        source: c.source,
                        review: c.review.clone(),
                    })
                })
                .collect(),
            guide_tubes: [
                tube_name(map, p.guide_tubes.map(|g| g[0])),
                tube_name(map, p.guide_tubes.map(|g| g[1])),
            ],
            arm_inside_field: p.arm_inside_field,
            verified: p.verified.clone(),
            sheet_disagreeing: p.disagreeing.clone(),
        })
        .collect()
}

/// A line per guide and cycle whose guides are known; `status` is what the guide faced.
fn guide_rows(records: &[Position], map: &SheetMap) -> Vec<GuideTubeRow> {
    let mut rows = Vec::new();
    for p in records {
        let Some(guides) = p.guide_tubes else {
            continue;
        };
        let flags = cycle_flags(p);
        for (i, tube) in guides.iter().enumerate() {
            rows.push(GuideTubeRow {
                tube: *tube,
                cycle: p.cycle,
                guide: i as u8 + 1,
                time_utc: utc(p.time_ns),
                flags: flags.clone(),
                label: map.label(tube),
                status: map.status(tube),
            });
        }
    }
    rows
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

fn html(
    run_id: &str,
    records: &[Position],
    map: &SheetMap,
    summary: Option<&sgloc_score::Summary>,
    detail: bool,
) -> String {
    let mut figures: Vec<(String, String, &str)> = Vec::new();
    let claw_records: usize = records.iter().map(|p| p.claws.len()).sum();
    let placed: usize = records
        .iter()
        .map(|p| p.claws.iter().filter(|c| c.tube.is_some()).count())
        .sum();
    let review = |wanted: Review| {
        records
            .iter()
            .map(|p| {
                p.claws
                    .iter()
                    .filter(|c| c.review.contains(&wanted))
                    .count()
            })
            .sum::<usize>()
    };
    let without_kinematics: usize = records
        .iter()
        .filter(|p| !p.kinematics && !unseen(p))
        .map(|p| p.claws.len())
        .sum();
    let flagged_cycles = records
        .iter()
        .filter(|p| cycle_flags(p).iter().any(|f| f != "arm_outside_field"))
        .count();
    figures.push((
        "cycles".into(),
        records.len().to_string(),
        "crawl cycles recorded",
    ));
    if let (Some(first), Some(last)) = (records.first(), records.last()) {
        figures.push(("from".into(), utc(first.time_ns), "first cycle (UTC)"));
        figures.push(("to".into(), utc(last.time_ns), "last cycle (UTC)"));
    }
    figures.push((
        "claws_placed".into(),
        format!("{placed} / {claw_records}"),
        "claws with a tube / claws recorded",
    ));
    figures.push((
        "needs_review".into(),
        review(Review::NeedsReview).to_string(),
        "claws flagged for review",
    ));
    figures.push((
        "corrected".into(),
        review(Review::Corrected).to_string(),
        "claws corrected by the four-claw check",
    ));
    figures.push((
        "no_kinematics".into(),
        without_kinematics.to_string(),
        "claws without the controller's state",
    ));
    figures.push((
        "flagged_cycles".into(),
        flagged_cycles.to_string(),
        "cycles with any flag",
    ));
    let verified = |state: &str| records.iter().filter(|p| p.verified == state).count();
    figures.push((
        "sheet_verified".into(),
        verified("sheet").to_string(),
        "cycles the sheet verified (both witnesses put every claw in one tube)",
    ));
    figures.push((
        "sheet_unverified".into(),
        verified("unverified").to_string(),
        "cycles the sheet could not verify",
    ));
    figures.push((
        "sheet_disagree".into(),
        verified("disagree").to_string(),
        "cycles the sheet disagrees with (review them)",
    ));
    let faced: std::collections::BTreeSet<Tube> = records
        .iter()
        .filter_map(|p| p.guide_tubes)
        .flatten()
        .collect();
    figures.push((
        "faced".into(),
        faced.len().to_string(),
        "tubes the probe guides faced",
    ));
    figures.push((
        "doubt".into(),
        map.count(Category::Doubt).to_string(),
        "tubes in doubt",
    ));
    let mut sources: std::collections::BTreeMap<&str, usize> = Default::default();
    for p in records {
        *sources.entry(p.pose_source.as_str()).or_default() += 1;
    }
    let sources: Vec<String> = sources.iter().map(|(k, n)| format!("{k} {n}")).collect();
    figures.push(("pose_sources".into(), sources.join(", "), "pose sources"));
    let outside = records.iter().filter(|p| !p.arm_inside_field).count();
    figures.push((
        "arm_outside".into(),
        outside.to_string(),
        "cycles with the arm or a guide outside the tube field",
    ));

    // Scored against the simulator's truth: only a simulated source has it.
    let mut score: Vec<(String, String, &str)> = Vec::new();
    if let Some(s) = summary {
        let c = &s.claws;
        let mm = |v: Option<f64>| v.map_or("?".to_owned(), |x| format!("{x:.2} mm"));
        score.push((
            "in_true_tube".into(),
            format!("{} / {}", c.in_true_tube, c.estimates),
            "claws in their true tube / estimated",
        ));
        score.push((
            "wrong_unflagged".into(),
            c.wrong_unflagged.to_string(),
            "claws in a wrong tube and not flagged",
        ));
        score.push((
            "claw_error".into(),
            format!(
                "mean {}, max {}",
                mm(s.claw_error_mm.mean),
                mm(s.claw_error_mm.max)
            ),
            "claw position error",
        ));
        score.push((
            "guides_right".into(),
            format!("{} / {}", s.probe_guides.right_tubes, s.probe_guides.cycles),
            "cycles with both probe guides at their true tubes",
        ));
    }
    let table = |rows: &[(String, String, &str)]| {
        let mut t = String::new();
        for (key, value, what) in rows {
            let _ = writeln!(
                t,
                "<tr data-key=\"{}\"><th>{}</th><td>{}</td></tr>",
                esc(key),
                esc(what),
                esc(value)
            );
        }
        t
    };

    let mut page = String::new();
    let _ = write!(
        page,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>sgloc report: {run}</title>\n<style>\n\
body{{font-family:sans-serif;margin:24px;color:#222}} table{{border-collapse:collapse;margin:8px 0 20px}}\n\
th,td{{border:1px solid #ccc;padding:3px 8px;text-align:left;font-size:13px}} th{{background:#f3f3f3}}\n\
img{{max-width:100%;border:1px solid #ccc}} .flag{{color:#8b0000;font-weight:bold}} figure{{margin:0 0 20px}}\n\
</style></head><body>\n<h1>Inspection session <span id=\"run\">{run}</span></h1>\n\
<p>The robot's positions on the tube sheet, cycle by cycle, and the tubes its probe guides faced. \
Maps are seen from below (the sheet's +x to the left, +y up). Files: \
<a href=\"cycles.csv\">cycles.csv</a>, <a href=\"guide_tubes.csv\">guide_tubes.csv</a>, \
<a href=\"map.png\">map.png</a>.</p>\n<h2>Figures</h2>\n<table id=\"figures\">\n{figures}</table>\n",
        run = esc(run_id),
        figures = table(&figures),
    );
    if !score.is_empty() {
        let _ = write!(
            page,
            "<h2>Score against the simulator's truth</h2>\n<table id=\"score\">\n{}</table>\n",
            table(&score)
        );
    }
    if detail {
        page.push_str("<figure><img id=\"map-detail\" src=\"map_detail.png\" alt=\"the robot's path on the tube sheet\"><figcaption>The path, cycle by cycle.</figcaption></figure>\n");
    }
    page.push_str("<figure><img id=\"map\" src=\"map.png\" alt=\"the whole tube sheet\"><figcaption>The whole tube sheet.</figcaption></figure>\n");
    page.push_str("<h2>Cycles</h2>\n<table id=\"cycles\">\n<tr><th>cycle</th><th>frame</th><th>time (UTC)</th><th>claws' tubes</th><th>probe guides</th><th>pose</th><th>check</th><th>the sheet</th><th>flags</th></tr>\n");
    for p in records {
        let claws: Vec<String> = p
            .claws
            .iter()
            .map(|c| {
                format!(
                    "{}: {}",
                    c.claw,
                    if c.tube.is_some() {
                        tube_name(map, c.tube)
                    } else {
                        "-".into()
                    }
                )
            })
            .collect();
        let guides = p.guide_tubes.map_or("-".to_owned(), |g| {
            format!(
                "{} {}",
                tube_name(map, Some(g[0])),
                tube_name(map, Some(g[1]))
            )
        });
        let flags = cycle_flags(p);
        let class = if flags.is_empty() {
            ""
        } else {
            " class=\"flag\""
        };
        let _ = writeln!(
            page,
            "<tr data-cycle=\"{}\"><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td{class}>{}</td></tr>",
            p.cycle,
            p.cycle,
            p.sequence,
            utc(p.time_ns),
            esc(&claws.join(", ")),
            esc(&guides),
            esc(&p.pose_source),
            esc(&p.check),
            esc(&witness(p, map)),
            esc(&flags.join(", "))
        );
    }
    page.push_str("</table>\n</body></html>\n");
    page
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn utc_dates_are_civil() {
        assert_eq!(utc(0), "1970-01-01T00:00:00.000Z");
        // 2026-12-17T16:39:43.250Z
        assert_eq!(utc(1_797_525_583_250_000_000), "2026-12-17T16:39:43.250Z");
        assert_eq!(utc(951_782_400_000_000_000), "2000-02-29T00:00:00.000Z");
    }

    #[test]
    fn html_escapes_what_it_shows() {
        assert_eq!(esc("<R1&C2>\""), "&lt;R1&amp;C2&gt;&quot;");
    }
}
