//! The summary as text: a line per cycle (each claw's tube, the true one when it is wrong,
//! its error and flags) and the totals.

use crate::Summary;

/// The per-cycle table of a run's summary and its totals (`summary.txt`, which `sgloc run`
/// prints at the end).
pub fn cycle_table(summary: &Summary, names: &sgloc_geometry::numbering::TubeNames) -> String {
    let mut out = String::new();
    let num = |v: Option<f64>| v.map_or("-".to_owned(), |x| format!("{x:.2}"));
    let tube = |t: Option<[i32; 2]>| {
        t.map_or("unseen".into(), |[row, col]| {
            names.label(sgloc_geometry::TubeId { row, col })
        })
    };
    out.push_str("cycle  claw: tube (true tube if wrong) error mm [flags]\n");
    for c in &summary.cycles {
        let claws: Vec<String> = c
            .claws
            .iter()
            .map(|k| {
                let wrong = k.tube.is_some_and(|t| t != k.true_tube);
                format!(
                    "{}: {}{} {}{}",
                    k.claw,
                    tube(k.tube),
                    if wrong {
                        format!(" (true {})", tube(Some(k.true_tube)))
                    } else {
                        String::new()
                    },
                    num(k.error_mm),
                    if k.flags.is_empty() {
                        String::new()
                    } else {
                        format!(" [{}]", k.flags.join(","))
                    }
                )
            })
            .collect();
        out.push_str(&format!("{:>5}  {}\n", c.cycle, claws.join("   ")));
    }
    let claws = &summary.claws;
    let err = &summary.claw_error_mm;
    out.push_str(&format!(
        "claws: {} estimates, {} in their true tube, {} corrected, {} flagged for review, {} wrong and unflagged; error mean {} max {} p95 {} mm; body error mean {} mm; probe guides right {}/{}\n",
        claws.estimates,
        claws.in_true_tube,
        claws.corrected,
        claws.needs_review,
        claws.wrong_unflagged,
        num(err.mean),
        num(err.max),
        num(err.p95),
        num(summary.body_error_mm.mean),
        summary.probe_guides.right_tubes,
        summary.probe_guides.cycles,
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cycle_table_names_wrong_tubes_and_flags() {
        let claw = |claw, tube, true_tube, error_mm, flags: &[&str]| crate::ClawScore {
            claw,
            tube,
            true_tube,
            error_mm,
            estimate_mm: None,
            flags: flags.iter().map(|f| f.to_string()).collect(),
            sheet_tube: None,
            sheet_error_mm: None,
        };
        let summary = Summary {
            claws: crate::summary::ClawCounts {
                estimates: 2,
                in_true_tube: 1,
                needs_review: 1,
                ..Default::default()
            },
            cycles: vec![crate::CycleScore {
                cycle: 3,
                frame: 30,
                claws: vec![
                    claw(1, Some([5, 9]), [5, 9], Some(1.0), &[]),
                    claw(2, Some([6, 9]), [5, 11], Some(2.0), &["needs_review"]),
                    claw(3, None, [5, 13], None, &[]),
                ],
                body_error_mm: None,
                body_mm: None,
                pose_source: String::new(),
                guide_tubes: None,
                true_guide_tubes: [[0, 0], [0, 0]],
                guides_right: None,
            }],
            ..Default::default()
        };
        let sheet = sgloc_geometry::TubeSheet::Lattice(sgloc_geometry::tubesheet::Lattice {
            outline: None,
            ..sgloc_geometry::tubesheet::hualong_one()
        });
        let table = cycle_table(
            &summary,
            &sgloc_geometry::numbering::TubeNames::sheet_numbers(&sheet),
        );
        let row = table
            .lines()
            .find(|l| l.trim_start().starts_with("3 "))
            .unwrap();
        assert!(row.contains("1: R5C9 1.00"), "{row}");
        assert!(
            row.contains("2: R6C9 (true R5C11) 2.00 [needs_review]"),
            "{row}"
        );
        assert!(row.contains("3: unseen -"), "{row}");
        assert!(table.contains("1 flagged for review"), "{table}");
    }
}
