//! The summary as text: a line per cycle (each claw's tube, the true one when it is wrong,
//! its error and flags) and the totals.

/// The per-cycle table of a run's summary and its totals (`summary.txt`, which `sgloc run`
/// prints at the end).
pub fn cycle_table(
    summary: &serde_json::Value,
    names: &sgloc_geometry::numbering::TubeNames,
) -> String {
    let mut out = String::new();
    let Some(cycles) = summary["cycles"].as_array() else {
        return out;
    };
    let num = |v: &serde_json::Value| v.as_f64().map_or("-".to_owned(), |x| format!("{x:.2}"));
    out.push_str("cycle  claw: tube (true tube if wrong) error mm [flags]\n");
    for c in cycles {
        let claws: Vec<String> = c["claws"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|k| {
                let tube = |t: &serde_json::Value| match (t[0].as_i64(), t[1].as_i64()) {
                    (Some(r), Some(col)) => names.label(sgloc_geometry::TubeId {
                        row: r as i32,
                        col: col as i32,
                    }),
                    _ => "unseen".into(),
                };
                let wrong = k["tube"].is_array() && k["tube"] != k["true_tube"];
                let flags: Vec<&str> = k["flags"]
                    .as_array()
                    .into_iter()
                    .flatten()
                    .filter_map(|f| f.as_str())
                    .collect();
                format!(
                    "{}: {}{} {}{}",
                    k["claw"],
                    tube(&k["tube"]),
                    if wrong {
                        format!(" (true {})", tube(&k["true_tube"]))
                    } else {
                        String::new()
                    },
                    num(&k["error_mm"]),
                    if flags.is_empty() {
                        String::new()
                    } else {
                        format!(" [{}]", flags.join(","))
                    }
                )
            })
            .collect();
        out.push_str(&format!(
            "{:>5}  {}\n",
            c["cycle"].as_u64().unwrap_or(0),
            claws.join("   ")
        ));
    }
    let claws = &summary["claws"];
    let err = &summary["claw_error_mm"];
    out.push_str(&format!(
        "claws: {} estimates, {} in their true tube, {} corrected, {} flagged for review, {} wrong and unflagged; error mean {} max {} p95 {} mm; body error mean {} mm; probe guides right {}/{}\n",
        claws["estimates"],
        claws["in_true_tube"],
        claws["corrected"],
        claws["needs_review"],
        claws["wrong_unflagged"],
        num(&err["mean"]),
        num(&err["max"]),
        num(&err["p95"]),
        num(&summary["body_error_mm"]["mean"]),
        summary["probe_guides"]["right_tubes"],
        summary["probe_guides"]["cycles"],
    ));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cycle_table_names_wrong_tubes_and_flags() {
        let summary = serde_json::json!({
            "claws": {"estimates": 2, "in_true_tube": 1, "corrected": 0, "needs_review": 1, "wrong_unflagged": 0},
            "claw_error_mm": {"mean": 1.0, "max": 2.0, "p95": 2.0},
            "body_error_mm": {"mean": 0.5},
            "probe_guides": {"cycles": 1, "right_tubes": 1},
            "cycles": [{"cycle": 3, "claws": [
                {"claw": 1, "tube": [5, 9], "true_tube": [5, 9], "error_mm": 1.0, "flags": []},
                {"claw": 2, "tube": [6, 9], "true_tube": [5, 11], "error_mm": 2.0, "flags": ["needs_review"]},
                {"claw": 3, "tube": null, "true_tube": [5, 13], "error_mm": null, "flags": []}
            ]}]
        });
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
