//! The claws' consistency check. After a crawl cycle the four claws sit in a fixed relative
//! tube pattern, so each snapped claw implies where the robot is; a claw whose implied
//! placement disagrees with the others' is corrected to the tube the pattern puts it in and
//! flagged for manual review. With no clear majority the check says so instead of guessing.

use crate::tubesheet::{TubeId, TubeSheet};
use nalgebra::{Point2, Vector2};

/// One visible claw after snapping.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SnappedClaw {
    pub claw: u32,
    pub tube: TubeId,
    pub centre_mm: Point2<f64>,
    /// This claw's place in the pattern, mm.
    pub pattern_mm: Vector2<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Every visible claw fits the pattern.
    Consistent,
    /// One claw disagreed with at least three that agree: it belongs in `expected`.
    /// Always to be confirmed by an operator.
    Corrected {
        claw: u32,
        observed: TubeId,
        expected: TubeId,
        expected_centre_mm: Point2<f64>,
    },
    /// Disagreement without a majority of three: nothing is corrected. `unconfirmed` are the
    /// claws that agree among themselves but are too few to outvote the rest: their tubes are
    /// no surer than the dissenters' (after a camera move, the dissenters may be the right
    /// ones), so they need review too.
    Ambiguous {
        disagreeing: Vec<u32>,
        unconfirmed: Vec<u32>,
        reason: String,
    },
    /// Fewer than two claws visible: nothing to compare.
    TooFew,
}

impl Verdict {
    pub fn needs_review(&self) -> bool {
        !matches!(self, Verdict::Consistent | Verdict::TooFew)
    }
}

/// Checks the snapped claws against the pattern on this tube sheet.
pub fn check(claws: &[SnappedClaw], sheet: &TubeSheet) -> Verdict {
    if claws.len() < 2 {
        return Verdict::TooFew;
    }
    let tolerance = sheet.pitch_mm() / 2.0;
    // Where each claw puts the pattern's origin.
    let origins: Vec<Point2<f64>> = claws.iter().map(|c| c.centre_mm - c.pattern_mm).collect();
    let supporters = |i: usize| -> Vec<usize> {
        (0..claws.len())
            .filter(|&j| (origins[j] - origins[i]).norm() < tolerance)
            .collect()
    };
    let mut best = supporters(0);
    for i in 1..claws.len() {
        let s = supporters(i);
        if s.len() > best.len() {
            best = s;
        }
    }
    if best.len() == claws.len() {
        return Verdict::Consistent;
    }
    let outliers: Vec<usize> = (0..claws.len()).filter(|j| !best.contains(j)).collect();
    let names = |idx: &[usize]| idx.iter().map(|&i| claws[i].claw).collect::<Vec<_>>();
    if outliers.len() == 1 && best.len() >= 3 {
        let k = outliers[0];
        let origin = best
            .iter()
            .map(|&i| origins[i].coords)
            .sum::<Vector2<f64>>()
            / best.len() as f64;
        let predicted = Point2::from(origin + claws[k].pattern_mm);
        return match sheet.snap(&predicted) {
            Some(s) if s.distance_mm < tolerance => Verdict::Corrected {
                claw: claws[k].claw,
                observed: claws[k].tube,
                expected: s.tube,
                expected_centre_mm: s.centre_mm,
            },
            _ => Verdict::Ambiguous {
                disagreeing: names(&outliers),
                unconfirmed: Vec::new(),
                reason: format!(
                    "the pattern puts claw {} at {predicted}, where there is no usable tube",
                    claws[k].claw
                ),
            },
        };
    }
    Verdict::Ambiguous {
        disagreeing: names(&outliers),
        unconfirmed: names(&best),
        reason: format!(
            "{} of {} claws agree; at least three must agree to correct one",
            best.len(),
            claws.len()
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::robot::RobotModel;
    use crate::tubesheet::hualong_one;

    fn placed(sheet: &TubeSheet, origin: Point2<f64>) -> Vec<SnappedClaw> {
        RobotModel::paper_default()
            .claws
            .iter()
            .map(|c| {
                let p = Vector2::new(c.pattern_mm[0], c.pattern_mm[1]);
                let s = sheet.snap(&(origin + p)).unwrap();
                SnappedClaw {
                    claw: c.claw,
                    tube: s.tube,
                    centre_mm: s.centre_mm,
                    pattern_mm: p,
                }
            })
            .collect()
    }

    #[test]
    fn table1_placements_are_consistent() {
        let sheet = TubeSheet::Lattice(hualong_one());
        // Claw 3 (pattern origin) of the four Fig. 6 positions.
        for origin in [
            (634.56, 912.5),
            (634.56, 562.5),
            (1413.98, 562.5),
            (1760.39, 562.5),
        ] {
            let claws = placed(&sheet, Point2::new(origin.0, origin.1));
            assert_eq!(check(&claws, &sheet), Verdict::Consistent);
        }
    }

    #[test]
    fn one_displaced_claw_of_four_is_corrected() {
        let sheet = TubeSheet::Lattice(hualong_one());
        for which in 0..4 {
            for (dr, dc) in [(1, 0), (0, 1), (-1, -1), (2, 0)] {
                let mut claws = placed(&sheet, Point2::new(1413.98, 562.5));
                let truth = claws[which].tube;
                let wrong = TubeId {
                    row: truth.row + dr,
                    col: truth.col + dc,
                };
                claws[which].tube = wrong;
                claws[which].centre_mm = sheet.centre(wrong).unwrap();
                let verdict = check(&claws, &sheet);
                assert_eq!(
                    verdict,
                    Verdict::Corrected {
                        claw: claws[which].claw,
                        observed: wrong,
                        expected: truth,
                        expected_centre_mm: sheet.centre(truth).unwrap()
                    }
                );
                assert!(verdict.needs_review());
            }
        }
    }

    #[test]
    fn two_disagreeing_claws_are_reported_not_guessed() {
        let sheet = TubeSheet::Lattice(hualong_one());
        let mut claws = placed(&sheet, Point2::new(1413.98, 562.5));
        for k in [0, 1] {
            let t = claws[k].tube;
            let wrong = TubeId {
                row: t.row + 1,
                col: t.col,
            };
            claws[k].tube = wrong;
            claws[k].centre_mm = sheet.centre(wrong).unwrap();
        }
        // Two against two: neither pair is confirmed.
        match check(&claws, &sheet) {
            Verdict::Ambiguous {
                mut disagreeing,
                mut unconfirmed,
                ..
            } => {
                disagreeing.append(&mut unconfirmed);
                disagreeing.sort();
                assert_eq!(disagreeing, vec![1, 2, 3, 4]);
            }
            other => panic!("{other:?}"),
        }
        // Three visible, one off: two agree, which is not enough to correct.
        let mut three = placed(&sheet, Point2::new(1413.98, 562.5))[..3].to_vec();
        let t = three[0].tube;
        three[0].tube = TubeId {
            row: t.row + 1,
            col: t.col,
        };
        three[0].centre_mm = sheet.centre(three[0].tube).unwrap();
        assert!(
            matches!(check(&three, &sheet), Verdict::Ambiguous { ref unconfirmed, .. } if unconfirmed.len() == 2)
        );
        assert_eq!(check(&three[..1], &sheet), Verdict::TooFew);
    }
}
