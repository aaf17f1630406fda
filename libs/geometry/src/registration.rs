//! The tube sheet as the camera sees it: thousands of tube openings on one plane, a lattice of
//! known pitch. From the openings' pixels alone this module
//!
//! 1. grows the lattice (`fit_lattice`): each opening gets its cell (a, b) in a local lattice
//!    frame L, from a seed near the image centre outwards, and `camera_from_lattice` is fitted
//!    by Levenberg–Marquardt over every matched opening;
//! 2. registers L on the site's sheet (`register`): which cell of the sheet is L's origin and
//!    which of the lattice's turns (6 for a triangular pitch, 4 for a square one) L is in, by the
//!    cells the camera sees without a tube (the field's outline, the divider lane, cells not
//!    drilled) and the plugged tubes. Every hypothesis is scored by the cells it cannot
//!    explain; the registration is absolute only when the best explains clearly more than the
//!    runner-up.
//!
//! Neither step reads the markers or the operator's count: this is the second witness.

use crate::camera::CameraModel;
use crate::lm::{Loss, Options};
use crate::pose::{initial_pose, refine_pose, PnpOptions, Pose};
use crate::tubesheet::{PitchKind, TubeId, TubeSheet, TubeStatus};
use crate::GeometryError;
use nalgebra::{Point2, Point3, Rotation3, Vector2, Vector3};
use std::collections::{HashMap, VecDeque};

/// What the camera shows at a cell of the lattice.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum CellSeen {
    /// A tube opening (a dark bore).
    Open,
    /// A tube end closed by a plug.
    Plugged,
    /// The sheet's cladding: no tube drilled here.
    Empty,
}

/// A lattice cell the camera saw, in the local lattice frame's axial coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ObservedCell {
    pub a: i32,
    pub b: i32,
    pub seen: CellSeen,
}

/// The lattice's two basis vectors in its own frame (u along x, v turned by 60° or 90°), mm.
pub fn lattice_basis(kind: PitchKind, pitch_mm: f64) -> (Vector2<f64>, Vector2<f64>) {
    match kind {
        PitchKind::Triangular => (
            Vector2::new(pitch_mm, 0.0),
            Vector2::new(0.5 * pitch_mm, 0.75f64.sqrt() * pitch_mm),
        ),
        PitchKind::Square => (Vector2::new(pitch_mm, 0.0), Vector2::new(0.0, pitch_mm)),
    }
}

/// The lattice's smallest turn onto itself, rad: 60° (triangular) or 90° (square).
fn turn_step_rad(kind: PitchKind) -> f64 {
    match kind {
        PitchKind::Triangular => std::f64::consts::FRAC_PI_3,
        PitchKind::Square => std::f64::consts::FRAC_PI_2,
    }
}

/// The turns that map the lattice onto itself: how many, and each as an integer matrix on
/// axial coordinates (columns: where u and v go).
fn turns(kind: PitchKind) -> Vec<[[i32; 2]; 2]> {
    // One turn: u -> v, v -> v - u (60°) or v -> -u (90°).
    let one = match kind {
        PitchKind::Triangular => [[0, 1], [-1, 1]],
        PitchKind::Square => [[0, 1], [-1, 0]],
    };
    let count = match kind {
        PitchKind::Triangular => 6,
        PitchKind::Square => 4,
    };
    let mut out = vec![[[1, 0], [0, 1]]];
    for _ in 1..count {
        let m: [[i32; 2]; 2] = *out.last().expect("one turn at least");
        // Columns are images of u and v: apply `one` after `m`.
        let apply = |c: [i32; 2]| {
            [
                c[0] * one[0][0] + c[1] * one[1][0],
                c[0] * one[0][1] + c[1] * one[1][1],
            ]
        };
        out.push([apply(m[0]), apply(m[1])]);
    }
    out
}

fn turn_cell(m: &[[i32; 2]; 2], a: i32, b: i32) -> (i32, i32) {
    (a * m[0][0] + b * m[1][0], a * m[0][1] + b * m[1][1])
}

/// The site's sheet indexed by lattice cell: each cell's tube and status, or no tube. Built
/// from the sheet's tubes (a lattice or a plant's map alike), whose lattice it infers.
#[derive(Debug, Clone)]
pub struct SheetGrid {
    pub kind: PitchKind,
    pub pitch_mm: f64,
    /// World position of cell (0, 0), mm, and the world basis vectors of a and b.
    origin_mm: Point2<f64>,
    u_mm: Vector2<f64>,
    v_mm: Vector2<f64>,
    min: (i32, i32),
    size: (usize, usize),
    cells: Vec<Option<(TubeId, TubeStatus)>>,
    /// Each cell's leg (0 or 1: the side of the divider lane it is on; all 0 when the sheet
    /// has no lane), and each cell's `CODE_*` as a camera in each leg sees it, a byte each (the
    /// search reads millions a frame): the divider plate hides the other leg, whose tubes it
    /// shows as plain plate (no tube).
    legs: Vec<u8>,
    codes_seen_from: [Vec<u8>; 2],
    /// Cells with a tube in service (the anchors the search tries).
    in_service: Vec<(i32, i32)>,
}

impl SheetGrid {
    /// The sheet's lattice and every tube's cell. Refused, naming the tube, when a tube is off
    /// its lattice place or two share a cell.
    pub fn new(sheet: &TubeSheet) -> Result<Self, GeometryError> {
        // A map's `no_tube` cells are as if it did not list them.
        let tubes: Vec<_> = sheet
            .tubes()
            .into_iter()
            .filter(|t| t.status != TubeStatus::NoTube)
            .collect();
        let pitch = sheet.pitch_mm();
        if tubes.len() < 7 {
            return Err(GeometryError::Invalid(format!(
                "the sheet has {} tubes: too few to register on",
                tubes.len()
            )));
        }
        // The lattice from a tube with a full ring of neighbours near the middle.
        let n = tubes.len() as f64;
        let mean = tubes
            .iter()
            .fold(Vector2::zeros(), |s, t| s + t.centre_mm.coords)
            / n;
        let mut by_distance: Vec<usize> = (0..tubes.len()).collect();
        by_distance.sort_by(|&i, &j| {
            let d = |k: usize| (tubes[k].centre_mm.coords - mean).norm_squared();
            d(i).total_cmp(&d(j))
        });
        let neighbours_of = |i: usize| -> Vec<Vector2<f64>> {
            let c = tubes[i].centre_mm;
            tubes
                .iter()
                .map(|t| t.centre_mm - c)
                .filter(|d| {
                    let r = d.norm();
                    r > 0.85 * pitch && r < 1.15 * pitch
                })
                .collect()
        };
        let (seed, neighbours) = by_distance
            .iter()
            .take(200)
            .map(|&i| (i, neighbours_of(i)))
            .find(|(_, ns)| ns.len() == 6 || ns.len() == 4)
            .ok_or_else(|| GeometryError::Invalid("no tube of the sheet has a full ring of neighbours one pitch away: is the pitch right?".into()))?;
        let kind = if neighbours.len() == 6 {
            PitchKind::Triangular
        } else {
            PitchKind::Square
        };
        let step = turn_step_rad(kind);
        // u: the neighbour at the smallest angle from the x axis, counter-clockwise; v: u
        // turned by the lattice's step.
        let from_x = |d: &Vector2<f64>| (d.y.atan2(d.x) + 1e-6).rem_euclid(std::f64::consts::TAU);
        let u = *neighbours
            .iter()
            .min_by(|a, b| from_x(a).total_cmp(&from_x(b)))
            .expect("a full ring");
        let v = Rotation3::from_axis_angle(&Vector3::z_axis(), step);
        let v = (v * Vector3::new(u.x, u.y, 0.0)).xy();
        let origin = tubes[seed].centre_mm;
        let inverse = nalgebra::Matrix2::from_columns(&[u, v])
            .try_inverse()
            .ok_or_else(|| {
                GeometryError::Numerical("the sheet's lattice basis is singular".into())
            })?;
        let mut placed = HashMap::with_capacity(tubes.len());
        for t in &tubes {
            let ab = inverse * (t.centre_mm - origin);
            let (a, b) = (ab.x.round() as i32, ab.y.round() as i32);
            let off = (t.centre_mm - (origin + u * a as f64 + v * b as f64)).norm();
            if off > 0.2 * pitch {
                return Err(GeometryError::Invalid(format!(
                    "tube {} at ({:.2}, {:.2}) mm is {off:.2} mm off its place on the sheet's {kind:?} lattice of pitch {pitch} mm",
                    t.id, t.centre_mm.x, t.centre_mm.y
                )));
            }
            if let Some((other, _)) = placed.insert((a, b), (t.id, t.status)) {
                return Err(GeometryError::Invalid(format!(
                    "tubes {other} and {} share one cell of the sheet's lattice",
                    t.id
                )));
            }
        }
        let (amin, amax) = placed
            .keys()
            .fold((i32::MAX, i32::MIN), |(lo, hi), (a, _)| {
                (lo.min(*a), hi.max(*a))
            });
        let (bmin, bmax) = placed
            .keys()
            .fold((i32::MAX, i32::MIN), |(lo, hi), (_, b)| {
                (lo.min(*b), hi.max(*b))
            });
        let size = ((amax - amin + 1) as usize, (bmax - bmin + 1) as usize);
        let mut cells = vec![None; size.0 * size.1];
        let mut codes = vec![CODE_NONE; size.0 * size.1];
        let mut in_service = Vec::new();
        for (&(a, b), &tube) in &placed {
            let index = (b - bmin) as usize * size.0 + (a - amin) as usize;
            cells[index] = Some(tube);
            codes[index] = code(Some(tube.1));
            if code(Some(tube.1)) == CODE_IN_SERVICE {
                in_service.push((a, b));
            }
        }
        in_service.sort_unstable();
        let lane = divider_lane(sheet);
        let mut legs = vec![0u8; size.0 * size.1];
        if let Some(lane) = &lane {
            for j in 0..size.1 {
                for i in 0..size.0 {
                    let p = origin + u * (i as i32 + amin) as f64 + v * (j as i32 + bmin) as f64;
                    legs[j * size.0 + i] = lane.leg(&p);
                }
            }
        }
        let seen_from = |leg: u8| -> Vec<u8> {
            codes
                .iter()
                .zip(&legs)
                .map(|(c, l)| if *l == leg { *c } else { CODE_NONE })
                .collect()
        };
        let codes_seen_from = if lane.is_some() {
            [seen_from(0), seen_from(1)]
        } else {
            [codes.clone(), codes.clone()]
        };
        Ok(Self {
            kind,
            pitch_mm: pitch,
            origin_mm: origin,
            u_mm: u,
            v_mm: v,
            min: (amin, bmin),
            size,
            cells,
            legs,
            codes_seen_from,
            in_service,
        })
    }

    /// The tube at a cell, and its status (`None`: no tube there, or off the sheet).
    pub fn at(&self, a: i32, b: i32) -> Option<(TubeId, TubeStatus)> {
        let (i, j) = (
            i64::from(a) - i64::from(self.min.0),
            i64::from(b) - i64::from(self.min.1),
        );
        if i < 0 || j < 0 || i >= self.size.0 as i64 || j >= self.size.1 as i64 {
            return None;
        }
        self.cells[j as usize * self.size.0 + i as usize]
    }

    /// World position of a cell, mm.
    pub fn world_mm(&self, a: i32, b: i32) -> Point2<f64> {
        self.origin_mm + self.u_mm * f64::from(a) + self.v_mm * f64::from(b)
    }

    /// The angle of the world's u from the world's x axis, rad.
    pub fn u_angle_rad(&self) -> f64 {
        self.u_mm.y.atan2(self.u_mm.x)
    }

    /// The cell of a tube.
    pub fn cell_of(&self, tube: TubeId) -> Option<(i32, i32)> {
        // Tubes are few enough (10^4) that a scan is cheap next to a frame's work.
        (0..self.size.1).find_map(|j| {
            (0..self.size.0).find_map(|i| {
                let c = self.cells[j * self.size.0 + i]?;
                (c.0 == tube).then_some((i as i32 + self.min.0, j as i32 + self.min.1))
            })
        })
    }
}

/// The divider lane between a sheet's two legs (its hot and cold halves): a straight band along
/// a world axis, `axis` 1 for a lane along x (at y = `at_mm`), 0 for one along y.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Lane {
    axis: usize,
    at_mm: f64,
}

impl Lane {
    fn leg(&self, p: &Point2<f64>) -> u8 {
        u8::from(p[self.axis] >= self.at_mm)
    }
}

/// A sheet's divider lane: the layout's own, or for a tube map the widest band free of tubes
/// across the field along x or y (at least two pitches wide, a tenth of the tubes or more on
/// each side). `None`: one leg (no lane the map shows).
fn divider_lane(sheet: &TubeSheet) -> Option<Lane> {
    if let Some(l) = sheet.lattice() {
        return l
            .outline
            .filter(|o| o.lane_half_width_mm > 0.0)
            .map(|o| Lane {
                axis: 1,
                at_mm: o.lane_y_mm,
            });
    }
    let tubes = sheet.tubes();
    let pitch = sheet.pitch_mm();
    let mut best: Option<(f64, Lane)> = None;
    for axis in [1, 0] {
        let mut along: Vec<f64> = tubes.iter().map(|t| t.centre_mm[axis]).collect();
        along.sort_by(f64::total_cmp);
        let tenth = along.len() / 10;
        for k in tenth.max(1)..along.len().saturating_sub(tenth) {
            let gap = along[k] - along[k - 1];
            if gap >= 2.0 * pitch && best.is_none_or(|(g, _)| gap > g) {
                best = Some((
                    gap,
                    Lane {
                        axis,
                        at_mm: 0.5 * (along[k] + along[k - 1]),
                    },
                ));
            }
        }
    }
    best.map(|(_, lane)| lane)
}

const CODE_NONE: u8 = 0;
const CODE_IN_SERVICE: u8 = 1;
const CODE_PLUGGED: u8 = 2;
const CODE_UNUSABLE: u8 = 3;

/// What the camera sees of a cell: a sleeved tube is open, a rod's cell or an empty one is
/// plain cladding, an unusable tube explains nothing (it may be open or blocked).
fn code(status: Option<TubeStatus>) -> u8 {
    match status {
        None | Some(TubeStatus::TieRod | TubeStatus::NoTube) => CODE_NONE,
        Some(TubeStatus::InService | TubeStatus::Sleeved) => CODE_IN_SERVICE,
        Some(TubeStatus::Plugged) => CODE_PLUGGED,
        Some(TubeStatus::Unusable) => CODE_UNUSABLE,
    }
}

/// The sheet's code each observation is explained by.
fn explaining_code(seen: CellSeen) -> u8 {
    match seen {
        CellSeen::Open => CODE_IN_SERVICE,
        CellSeen::Plugged => CODE_PLUGGED,
        CellSeen::Empty => CODE_NONE,
    }
}

/// One placement of the local lattice on the sheet: L's cell (0, 0) at sheet cell `anchor`,
/// turned by `turn` steps (of 60° or 90°) from the sheet's own axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Placement {
    pub turn: u8,
    pub anchor: (i32, i32),
    /// Cells it cannot explain: an opening where the sheet has no tube in service, a plug where
    /// it has none, a cell without a tube where it has one.
    pub mismatches: u32,
}

/// A placement's bound: what it leaves unexplained of the first cells, its turn and anchor.
type Bound = (u32, u8, (i32, i32));

/// The two placements that explain the most, ranked by their count and then by their place in
/// the search's order.
#[derive(Debug, Default)]
struct BestTwo([Option<(Placement, usize)>; 2]);

impl BestTwo {
    fn offer(&mut self, p: Placement, order: usize) {
        let key = |e: &(Placement, usize)| (e.0.mismatches, e.1);
        let entry = (p, order);
        match self.0 {
            [None, _] => self.0[0] = Some(entry),
            [Some(b0), _] if key(&entry) < key(&b0) => self.0 = [Some(entry), Some(b0)],
            [Some(_), None] => self.0[1] = Some(entry),
            [Some(_), Some(b1)] if key(&entry) < key(&b1) => self.0[1] = Some(entry),
            [Some(_), Some(_)] => {}
        }
    }

    /// A placement counting more than this cannot be among the two.
    fn limit(&self) -> u32 {
        self.0[1].map_or(u32::MAX, |e| e.0.mismatches)
    }

    fn placements(&self) -> [Option<Placement>; 2] {
        self.0.map(|e| e.map(|(p, _)| p))
    }
}

/// The lattice registered on the sheet.
#[derive(Debug, Clone)]
pub struct Registration {
    pub best: Placement,
    /// The next best placement (`None`: the sheet allows no other).
    pub runner_up: Option<Placement>,
    /// `world_from_lattice`: L's frame placed on the sheet (z = 0 on both).
    pub world_from_lattice: Pose,
    /// Cells seen without an opening (empty or plugged): what can tell one placement from another.
    pub informative_cells: u32,
    /// The runner-up explains this many cells fewer than the best.
    pub margin: u32,
    /// The best placement is the only one the view allows (see `RegistrationRule`).
    pub absolute: bool,
}

/// When a placement is the only one the view allows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RegistrationRule {
    /// Cells the runner-up must fail to explain beyond the best's failures.
    pub min_margin_cells: u32,
    /// The best may fail to explain at most this share of the cells seen without an opening
    /// by what nothing in front of the sheet makes: an opening where the site has no tube in
    /// service, a plug where it has none (a stain read as a plug, a glint as a bore) ...
    pub max_unexplained_share: f64,
    /// ... and at most this share by plain surface where the site has a tube, which a plate or
    /// a hose in front of the sheet shows (the robot's body, lit as bright as the cladding).
    pub max_covered_share: f64,
}

impl Default for RegistrationRule {
    fn default() -> Self {
        Self {
            min_margin_cells: 8,
            max_unexplained_share: 0.1,
            max_covered_share: 0.3,
        }
    }
}

/// The placement of the observed cells on the sheet that explains them best, and how much
/// better than the next. Every turn and every cell in service as L's origin is tried.
pub fn register(
    grid: &SheetGrid,
    observed: &[ObservedCell],
    rule: &RegistrationRule,
) -> Option<Registration> {
    // Cells without an opening first, then the openings next to them, then the rest: a wrong
    // placement fails on them first, and leaves the search early.
    let open: std::collections::HashSet<(i32, i32)> = observed
        .iter()
        .filter(|c| c.seen == CellSeen::Open)
        .map(|c| (c.a, c.b))
        .collect();
    let mut ordered: Vec<ObservedCell> = observed
        .iter()
        .copied()
        .filter(|c| c.seen != CellSeen::Open)
        .collect();
    // Spread over the view (a hash of the cell), so that the first few already sample every
    // part of the outline, the lane and the plugs.
    let spread = |c: &ObservedCell| {
        (c.a as u32 as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (c.b as u32 as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
    };
    ordered.sort_by_key(|c| {
        spread(c)
            .rotate_left(29)
            .wrapping_mul(0x1656_67B1_9E37_79F9)
    });
    let informative = ordered.len() as u32;
    let near_edge = |c: &ObservedCell| {
        [(1, 0), (-1, 0), (0, 1), (0, -1), (1, -1), (-1, 1)]
            .iter()
            .any(|(da, db)| !open.contains(&(c.a + da, c.b + db)))
    };
    let (edge, inner): (Vec<ObservedCell>, Vec<ObservedCell>) = observed
        .iter()
        .copied()
        .filter(|c| c.seen == CellSeen::Open)
        .partition(near_edge);
    ordered.extend(edge);
    ordered.extend(inner);
    let turns = turns(grid.kind);
    // The sheet's codes padded by the view's reach on every side, so a placement's cell is
    // the anchor's index plus a fixed offset, always inside (the padding has no tube).
    let reach = ordered
        .iter()
        .map(|c| c.a.abs() + c.b.abs())
        .max()
        .unwrap_or(0) as usize
        + 1;
    let (w, h) = (grid.size.0 + 2 * reach, grid.size.1 + 2 * reach);
    // As a camera in each leg sees the sheet: the divider hides the other leg's tubes (a view
    // across it shows the plate, read as no tube).
    let padded = |seen: &[u8]| {
        let mut codes = vec![CODE_NONE; w * h];
        for j in 0..grid.size.1 {
            let row = &seen[j * grid.size.0..(j + 1) * grid.size.0];
            codes[(j + reach) * w + reach..(j + reach) * w + reach + grid.size.0]
                .copy_from_slice(row);
        }
        codes
    };
    let codes_from = [
        padded(&grid.codes_seen_from[0]),
        padded(&grid.codes_seen_from[1]),
    ];
    let leg_of = |anchor: (i32, i32)| {
        grid.legs[(anchor.1 - grid.min.1) as usize * grid.size.0 + (anchor.0 - grid.min.0) as usize]
            as usize
    };
    let index_of = |a: i32, b: i32| -> usize {
        ((b - grid.min.1) as i64 + reach as i64) as usize * w
            + ((a - grid.min.0) as i64 + reach as i64) as usize
    };
    // Each cell turned, as an offset from the anchor's index, with the code that explains it.
    let turned: Vec<Vec<(isize, u8)>> = turns
        .iter()
        .map(|m| {
            ordered
                .iter()
                .map(|c| {
                    let (a, b) = turn_cell(m, c.a, c.b);
                    (
                        b as isize * w as isize + a as isize,
                        explaining_code(c.seen),
                    )
                })
                .collect()
        })
        .collect();
    // The anchor is a seen opening, so in the camera's leg. Counts the cells from `from` on,
    // `mismatches` already found before them, until more than `limit`.
    let unexplained = |cells: &[(isize, u8)],
                       anchor: (i32, i32),
                       from: usize,
                       mut mismatches: u32,
                       limit: u32| {
        let codes = &codes_from[leg_of(anchor)];
        let base = index_of(anchor.0, anchor.1) as isize;
        // Eight cells at a time without a branch each: whether a cell is explained is close
        // to a coin toss for a wrong placement, which a branch per cell mispredicts.
        for group in cells[from.min(cells.len())..].chunks(8) {
            mismatches += group
                .iter()
                .map(|&(offset, wanted)| u32::from(codes[(base + offset) as usize] != wanted))
                .sum::<u32>();
            if mismatches > limit {
                break;
            }
        }
        mismatches
    };
    // A bound first: what each placement leaves unexplained of the first cells (the most
    // telling) is at most what it leaves of them all. Placements are then counted in full from
    // the lowest bound up (going on from the bound's cells), until a bound passes the
    // runner-up's count: no placement after it can beat the best two.
    const PROBE: usize = 32;
    // The search on the cores there are (the sheet stage is off the frame path, at a lower
    // priority: it takes what the chain leaves).
    let bounds_of = |k: usize| -> Vec<Bound> {
        grid.in_service
            .iter()
            .map(|&anchor| {
                (
                    unexplained(
                        &turned[k][..turned[k].len().min(PROBE)],
                        anchor,
                        0,
                        0,
                        u32::MAX,
                    ),
                    k as u8,
                    anchor,
                )
            })
            .collect()
    };
    let n_turns = turns.len();
    let threads = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .max(1);
    let bounds: Vec<Bound> = if threads > 1 {
        let threads = threads.min(n_turns);
        std::thread::scope(|scope| {
            let bounds_of = &bounds_of;
            let handles: Vec<_> = (0..threads)
                .map(|t| {
                    scope.spawn(move || {
                        (t..n_turns)
                            .step_by(threads)
                            .flat_map(bounds_of)
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().expect("a bounds thread"))
                .collect()
        })
    } else {
        (0..n_turns).flat_map(bounds_of).collect()
    };
    // From the lowest bound up (bounds are at most `PROBE`), in the order they came within one.
    let mut by_bound: Vec<Vec<Bound>> = vec![Vec::new(); PROBE + 1];
    for b in bounds {
        by_bound[(b.0 as usize).min(PROBE)].push(b);
    }
    let bounds: Vec<Bound> = by_bound.into_iter().flatten().collect();
    // The best two so far by (count, place in the bound order): the same two whichever core
    // counts which placement first.
    let best = std::sync::Mutex::new(BestTwo::default());
    let limit = std::sync::atomic::AtomicU32::new(u32::MAX);
    let next = std::sync::atomic::AtomicUsize::new(0);
    const CHUNK: usize = 256;
    let count_from_bounds = || loop {
        let start = next.fetch_add(CHUNK, std::sync::atomic::Ordering::Relaxed);
        if start >= bounds.len() {
            return;
        }
        for (order, &(bound, k, anchor)) in bounds.iter().enumerate().skip(start).take(CHUNK) {
            let now = limit.load(std::sync::atomic::Ordering::Relaxed);
            if bound > now {
                // Every later placement's bound is as high: none can be among the best two.
                next.store(bounds.len(), std::sync::atomic::Ordering::Relaxed);
                return;
            }
            let mismatches = unexplained(&turned[k as usize], anchor, PROBE, bound, now);
            if mismatches > now {
                continue;
            }
            let mut top = best.lock().expect("the best two");
            top.offer(
                Placement {
                    turn: k,
                    anchor,
                    mismatches,
                },
                order,
            );
            limit.store(top.limit(), std::sync::atomic::Ordering::Relaxed);
        }
    };
    if threads > 1 {
        std::thread::scope(|scope| {
            for _ in 0..threads {
                scope.spawn(count_from_bounds);
            }
        });
    } else {
        count_from_bounds();
    }
    let best = best.into_inner().expect("the best two").placements();
    let best_placement = best[0]?;
    let runner_up = best[1];
    let margin = runner_up.map_or(u32::MAX, |r| r.mismatches - best_placement.mismatches);
    // The best's failures by kind: plain surface where the site has a tube (something in front
    // of the sheet can show that), and the rest (nothing in front of it can).
    let k = best_placement.turn as usize;
    let codes = &codes_from[leg_of(best_placement.anchor)];
    let base = index_of(best_placement.anchor.0, best_placement.anchor.1) as isize;
    let covered = turned[k]
        .iter()
        .filter(|&&(offset, wanted)| {
            wanted == CODE_NONE && codes[(base + offset) as usize] != CODE_NONE
        })
        .count() as u32;
    let contradicted = best_placement.mismatches - covered;
    let of_informative = |share: f64| share * f64::from(informative.max(1));
    let absolute = margin >= rule.min_margin_cells
        && f64::from(contradicted) <= of_informative(rule.max_unexplained_share)
        && f64::from(best_placement.mismatches) <= of_informative(rule.max_covered_share);
    let angle = grid.u_angle_rad()
        + best_placement.turn as f64 * std::f64::consts::TAU / turns.len() as f64;
    let origin = grid.world_mm(best_placement.anchor.0, best_placement.anchor.1);
    let world_from_lattice = Pose {
        rotation: Rotation3::from_axis_angle(&Vector3::z_axis(), angle),
        translation: Vector3::new(origin.x, origin.y, 0.0),
    };
    Some(Registration {
        best: best_placement,
        runner_up,
        world_from_lattice,
        informative_cells: informative,
        margin,
        absolute,
    })
}

/// A matched opening: its cell (a, b) and its index among the openings.
type Matched = (i32, i32, usize);

/// The lattice fitted to the openings.
#[derive(Debug, Clone)]
pub struct LatticeFit {
    pub kind: PitchKind,
    pub pitch_mm: f64,
    /// The local lattice frame L (cell (a, b) at a·u + b·v, z = 0 on the sheet, z into the tubes).
    pub camera_from_lattice: Pose,
    /// (a, b, index of the opening) of every opening matched to a cell.
    pub matched: Vec<(i32, i32, usize)>,
    /// Cells the fit puts in the image without an opening: (a, b, pixel).
    pub unmatched: Vec<(i32, i32, Point2<f64>)>,
    pub rms_px: f64,
    /// 6x6 covariance of `camera_from_lattice`'s (ω, v) for unit pixel noise.
    pub covariance: Option<nalgebra::Matrix6<f64>>,
}

impl LatticeFit {
    /// Where the lattice frame puts cell (a, b), mm.
    pub fn cell_mm(&self, a: i32, b: i32) -> Point2<f64> {
        let (u, v) = lattice_basis(self.kind, self.pitch_mm);
        Point2::from(u * f64::from(a) + v * f64::from(b))
    }
}

/// How the lattice is grown and fitted.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatticeOptions {
    /// An opening belongs to a predicted cell when it is this share of a cell's spacing from it.
    pub match_share: f64,
    /// Fewest openings a fit needs.
    pub min_openings: usize,
    /// Cells up to this many steps from a matched opening are predicted (the cladding past the
    /// field's outline, the divider lane; at most 250).
    pub margin_cells: i32,
}

impl Default for LatticeOptions {
    fn default() -> Self {
        Self {
            match_share: 0.3,
            min_openings: 30,
            margin_cells: 5,
        }
    }
}

/// Nearest-neighbour look-up of points in a dense grid of square buckets over their box.
struct Buckets {
    size: f64,
    origin: (f64, f64),
    cols: i64,
    rows: i64,
    /// Points of bucket k: `order[start[k]..start[k + 1]]`.
    start: Vec<usize>,
    order: Vec<usize>,
}

impl Buckets {
    fn new(points: &[Point2<f64>], size: f64) -> Self {
        let (mut lo, mut hi) = (
            (f64::INFINITY, f64::INFINITY),
            (f64::NEG_INFINITY, f64::NEG_INFINITY),
        );
        for p in points {
            lo = (lo.0.min(p.x), lo.1.min(p.y));
            hi = (hi.0.max(p.x), hi.1.max(p.y));
        }
        if points.is_empty() {
            lo = (0.0, 0.0);
            hi = (0.0, 0.0);
        }
        let cols = ((hi.0 - lo.0) / size).floor() as i64 + 1;
        let rows = ((hi.1 - lo.1) / size).floor() as i64 + 1;
        let mut buckets = Self {
            size,
            origin: lo,
            cols,
            rows,
            start: vec![0; (cols * rows) as usize + 1],
            order: vec![0; points.len()],
        };
        let keys: Vec<usize> = points
            .iter()
            .map(|p| buckets.index(buckets.key(p)).expect("inside the box"))
            .collect();
        for &k in &keys {
            buckets.start[k + 1] += 1;
        }
        for k in 0..(cols * rows) as usize {
            buckets.start[k + 1] += buckets.start[k];
        }
        let mut fill = buckets.start.clone();
        for (i, &k) in keys.iter().enumerate() {
            buckets.order[fill[k]] = i;
            fill[k] += 1;
        }
        buckets
    }

    fn key(&self, p: &Point2<f64>) -> (i64, i64) {
        (
            ((p.x - self.origin.0) / self.size).floor() as i64,
            ((p.y - self.origin.1) / self.size).floor() as i64,
        )
    }

    fn index(&self, (kx, ky): (i64, i64)) -> Option<usize> {
        (kx >= 0 && ky >= 0 && kx < self.cols && ky < self.rows)
            .then(|| (ky * self.cols + kx) as usize)
    }

    fn around(&self, p: &Point2<f64>) -> impl Iterator<Item = usize> + '_ {
        let (kx, ky) = self.key(p);
        (-1..=1)
            .flat_map(move |dy| (-1..=1).filter_map(move |dx| self.index((kx + dx, ky + dy))))
            .flat_map(move |k| self.order[self.start[k]..self.start[k + 1]].iter().copied())
    }

    /// The nearest point within `radius` (at most one bucket size) of `p`.
    fn nearest(&self, points: &[Point2<f64>], p: &Point2<f64>, radius: f64) -> Option<usize> {
        let mut best: Option<(f64, usize)> = None;
        for i in self.around(p) {
            let d = (points[i] - p).norm_squared();
            if d <= radius * radius && best.is_none_or(|(bd, _)| d < bd) {
                best = Some((d, i));
            }
        }
        best.map(|(_, i)| i)
    }

    /// Every point within `radius` (at most one bucket size) of `p`, but `p`'s own index.
    fn within(
        &self,
        points: &[Point2<f64>],
        p: &Point2<f64>,
        radius: f64,
        own: usize,
    ) -> Vec<usize> {
        self.around(p)
            .filter(|&i| i != own && (points[i] - p).norm_squared() <= radius * radius)
            .collect()
    }
}

/// Grows the lattice over the openings (pixels) and fits `camera_from_lattice` to every
/// opening it matched, then predicts the cells between and around them.
pub fn fit_lattice(
    camera: &CameraModel,
    kind: PitchKind,
    pitch_mm: f64,
    openings_px: &[Point2<f64>],
    options: &LatticeOptions,
) -> Result<LatticeFit, GeometryError> {
    if openings_px.len() < options.min_openings {
        return Err(GeometryError::Invalid(format!(
            "{} tube openings found: a lattice needs {}",
            openings_px.len(),
            options.min_openings
        )));
    }
    let spacing = typical_spacing(openings_px)?;
    let buckets = Buckets::new(openings_px, 2.0 * spacing);
    let cells = grow(openings_px, &buckets, kind, spacing, options)?;
    let (u, v) = lattice_basis(kind, pitch_mm);
    let plane = |a: i32, b: i32| Point3::from((u * f64::from(a) + v * f64::from(b)).push(0.0));
    let mut matched: Vec<(i32, i32, usize)> = cells.iter().map(|(&(a, b), &i)| (a, b, i)).collect();
    matched.sort_unstable();
    // Thousands of points: a pose good to 1e-9 of a step is far below what they say.
    let robust = PnpOptions {
        lm: Options {
            loss: Loss::Huber { delta: 1.0 },
            max_iterations: 30,
            gradient_tolerance: 1e-9,
            step_tolerance: 1e-9,
            cost_tolerance: 1e-12,
            ..Options::default()
        },
    };
    // The first pose from openings spread over the grown region (a few hundred say as much
    // about it as thousands); every opening counts in the fits after it.
    // Every `at_most`-th share of the matched openings, spread over them (sorted by cell): the
    // sheet's points and their pixels.
    let points = |matched: &[Matched], at_most: usize| -> (Vec<Point3<f64>>, Vec<Point2<f64>>) {
        let every = (matched.len() / at_most).max(1);
        matched
            .iter()
            .step_by(every)
            .map(|&(a, b, i)| (plane(a, b), openings_px[i]))
            .unzip()
    };
    let (world, pixels) = points(&matched, FIRST_FIT_OPENINGS);
    let start = initial_pose(camera, &world, &pixels)?;
    let mut solution = refine_pose(camera, &world, &pixels, start, &robust)?;
    // Predict every cell around the grown region, match the openings the growth missed, and
    // fit again: at least twice (the second pass sees the cells the better pose reaches), and on
    // while a pass reaches more (the growth can stop short of part of the view: a local basis
    // carried round the robot's body; the pose over thousands of openings carries on past it).
    let mut unmatched = Vec::new();
    for pass in 0..MAX_PREDICTION_PASSES {
        let before = matched.len();
        let pose = solution.camera_from_world;
        let (amin, amax) = matched.iter().fold((i32::MAX, i32::MIN), |(lo, hi), c| {
            (lo.min(c.0), hi.max(c.0))
        });
        let (bmin, bmax) = matched.iter().fold((i32::MAX, i32::MIN), |(lo, hi), c| {
            (lo.min(c.1), hi.max(c.1))
        });
        let m = options.margin_cells;
        let (a0, b0) = (amin - m, bmin - m);
        let (na, nb) = ((amax + m - a0 + 2) as usize, (bmax + m - b0 + 1) as usize);
        let cell_index = |a: i32, b: i32| (b - b0) as usize * na + (a - a0) as usize;
        // Every cell's pixel once (one column more: a cell's spacing is to its neighbour).
        let projected: Vec<Option<Point2<f64>>> = (0..na * nb)
            .map(|k| {
                let (a, b) = (a0 + (k % na) as i32, b0 + (k / na) as i32);
                camera.project(&pose.transform(&plane(a, b))).ok()
            })
            .collect();
        let at = |a: i32, b: i32| projected[cell_index(a, b)];
        // How many cells each cell is from the nearest matched opening (up to the margin): only
        // cells near the openings are predicted, not the far side of the divider lane, which the
        // divider plate hides.
        let mut steps = vec![u8::MAX; na * nb];
        let mut front: VecDeque<(i32, i32)> = matched.iter().map(|&(a, b, _)| (a, b)).collect();
        for &(a, b) in &front {
            steps[cell_index(a, b)] = 0;
        }
        while let Some((a, b)) = front.pop_front() {
            let here = steps[cell_index(a, b)];
            if i32::from(here) >= m {
                continue;
            }
            for &(da, db) in neighbour_steps(kind) {
                let (x, y) = (a + da, b + db);
                if x < a0 || y < b0 || x >= a0 + na as i32 - 1 || y >= b0 + nb as i32 {
                    continue;
                }
                let k = cell_index(x, y);
                if steps[k] == u8::MAX {
                    steps[k] = here + 1;
                    front.push_back((x, y));
                }
            }
        }
        // Which cell each opening went to and how far off (flat tables: thousands of cells a pass).
        let mut taken: Vec<Option<(i32, i32, f64)>> = vec![None; openings_px.len()];
        let mut predicted = Vec::new();
        for a in amin - m..=amax + m {
            for b in bmin - m..=bmax + m {
                if steps[cell_index(a, b)] == u8::MAX {
                    continue;
                }
                let Some(px) = at(a, b) else { continue };
                if px.x < 0.0
                    || px.y < 0.0
                    || px.x > f64::from(camera.width_px) - 1.0
                    || px.y > f64::from(camera.height_px) - 1.0
                {
                    continue;
                }
                // The cell's spacing in the image here: its neighbour's projection.
                let local = at(a + 1, b).map_or(spacing, |q| (q - px).norm());
                let found = buckets.nearest(openings_px, &px, options.match_share * local);
                if let Some(i) = found {
                    let d = (openings_px[i] - px).norm();
                    if taken[i].is_none_or(|(_, _, bd)| d < bd) {
                        if let Some((pa, pb, _)) = taken[i].replace((a, b, d)) {
                            predicted.push((pa, pb, None));
                        }
                        predicted.push((a, b, Some(i)));
                        continue;
                    }
                }
                predicted.push((a, b, None));
            }
        }
        // An opening keeps only the cell nearest it; a cell that lost it is unmatched.
        let mut next = Vec::new();
        unmatched.clear();
        let mut holding = vec![false; na * nb];
        for &(a, b, _) in taken.iter().flatten() {
            holding[cell_index(a, b)] = true;
        }
        let mut seen_cells = vec![false; na * nb];
        for (a, b, opening) in predicted {
            let k = cell_index(a, b);
            match opening {
                Some(i) if taken[i].is_some_and(|(ta, tb, _)| (ta, tb) == (a, b)) => {
                    if !std::mem::replace(&mut seen_cells[k], true) {
                        next.push((a, b, i));
                    }
                }
                _ => {
                    if !holding[k] && !std::mem::replace(&mut seen_cells[k], true) {
                        if let Some(px) = at(a, b) {
                            unmatched.push((a, b, px));
                        }
                    }
                }
            }
        }
        next.sort_unstable();
        matched = next;
        // The passes' fits only carry the prediction on: openings spread over the matched
        // ones; the last fit is to every opening.
        let (world, pixels) = points(&matched, PASS_FIT_OPENINGS);
        solution = refine_pose(camera, &world, &pixels, pose, &robust)?;
        if pass >= 1 && matched.len() <= before + (before / 100).max(3) {
            break;
        }
    }
    // An opening far off its cell after the fit is something else that looks like one (a
    // probe guide seen end on, a hose's dark edge): it leaves the fit, and its cell is unmatched.
    let pose = solution.camera_from_world;
    let limit = (5.0 * solution.report.rms_block_norm).max(1.0);
    let (kept, dropped): (Vec<Matched>, Vec<Matched>) = matched.iter().partition(|&&(a, b, i)| {
        camera
            .project(&pose.transform(&plane(a, b)))
            .is_ok_and(|px| (px - openings_px[i]).norm() <= limit)
    });
    for &(a, b, _) in &dropped {
        if let Ok(px) = camera.project(&pose.transform(&plane(a, b))) {
            unmatched.push((a, b, px));
        }
    }
    matched = kept;
    let (world, pixels) = points(&matched, usize::MAX);
    solution = refine_pose(camera, &world, &pixels, pose, &robust)?;
    unmatched.sort_by_key(|&(a, b, _)| (a, b));
    let covariance = solution.covariance(1.0);
    Ok(LatticeFit {
        kind,
        pitch_mm,
        camera_from_lattice: solution.camera_from_world,
        matched,
        unmatched,
        rms_px: solution.report.rms_block_norm,
        covariance,
    })
}

/// At most this many passes predict the cells around the matched ones.
const MAX_PREDICTION_PASSES: usize = 8;

/// How many of the grown region's openings the first pose is fitted to.
const FIRST_FIT_OPENINGS: usize = 600;
/// How many of the matched openings each prediction pass's fit takes.
const PASS_FIT_OPENINGS: usize = 1500;

/// The median distance from an opening to its nearest neighbour, px.
fn typical_spacing(points: &[Point2<f64>]) -> Result<f64, GeometryError> {
    let (mut lo, mut hi) = (
        (f64::INFINITY, f64::INFINITY),
        (f64::NEG_INFINITY, f64::NEG_INFINITY),
    );
    for p in points {
        lo = (lo.0.min(p.x), lo.1.min(p.y));
        hi = (hi.0.max(p.x), hi.1.max(p.y));
    }
    // Buckets twice the spacing of points spread evenly over their box.
    let area = ((hi.0 - lo.0) * (hi.1 - lo.1)).max(1.0);
    // (A lattice's nearest neighbours are within about this, whatever its kind; twice it reaches
    // past gaps.)
    let size = 2.0 * (area / points.len() as f64).sqrt().max(1.0);
    let buckets = Buckets::new(points, size);
    // A median over a thousand openings spread over the view says as much as over them all.
    let sampled: Vec<usize> = (0..points.len())
        .step_by((points.len() / 1000).max(1))
        .collect();
    let mut nearest: Vec<f64> = Vec::with_capacity(sampled.len());
    for &i in &sampled {
        let p = &points[i];
        let d = buckets
            .within(points, p, size, i)
            .iter()
            .map(|&j| (points[j] - p).norm())
            .fold(f64::INFINITY, f64::min);
        if d.is_finite() {
            nearest.push(d);
        }
    }
    if nearest.len() < sampled.len() / 2 {
        return Err(GeometryError::Invalid(
            "the openings do not stand in a lattice (most have no near neighbour)".into(),
        ));
    }
    nearest.sort_by(f64::total_cmp);
    Ok(nearest[nearest.len() / 2])
}

/// Axial steps to a cell's neighbours.
pub fn neighbour_steps(kind: PitchKind) -> &'static [(i32, i32)] {
    match kind {
        PitchKind::Triangular => &[(1, 0), (-1, 0), (0, 1), (0, -1), (1, -1), (-1, 1)],
        PitchKind::Square => &[(1, 0), (-1, 0), (0, 1), (0, -1)],
    }
}

/// Assigns cells to openings from a seed near the middle outwards, each step predicted from
/// the local image basis (a homography is locally affine, and the distortion smooth).
fn grow(
    points: &[Point2<f64>],
    buckets: &Buckets,
    kind: PitchKind,
    spacing: f64,
    options: &LatticeOptions,
) -> Result<HashMap<(i32, i32), usize>, GeometryError> {
    let ring = neighbour_steps(kind).len();
    let centre = points.iter().fold(Vector2::zeros(), |s, p| s + p.coords) / points.len() as f64;
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&i, &j| {
        (points[i].coords - centre)
            .norm_squared()
            .total_cmp(&(points[j].coords - centre).norm_squared())
    });
    // Try seeds from the middle outwards until one grows over most of the openings.
    let mut best: HashMap<(i32, i32), usize> = HashMap::new();
    for &seed in order.iter().take(40) {
        let Some([e1, e2]) = seed_basis(points, buckets, seed, ring, spacing) else {
            continue;
        };
        let cells = grow_from(points, buckets, kind, seed, e1, e2, options.match_share);
        if cells.len() > best.len() {
            best = cells;
        }
        if best.len() * 2 > points.len() {
            break;
        }
    }
    if best.len() < options.min_openings {
        return Err(GeometryError::Invalid(format!(
            "the lattice grew over {} of {} openings: too few to fit (the sheet is not in view, or the pitch is not the site's)",
            best.len(),
            points.len()
        )));
    }
    Ok(best)
}

/// The image's basis at `seed` from its ring of neighbours, or `None` where the ring is not a
/// lattice's (a neighbour missing, a droplet beside it). The view may be oblique: the ring is an
/// affine image of the lattice's, foreshortened up to half along one direction (so not every
/// neighbour is within one spacing) but still the seed's `ring` nearest points, in opposite pairs.
fn seed_basis(
    points: &[Point2<f64>],
    buckets: &Buckets,
    seed: usize,
    ring: usize,
    spacing: f64,
) -> Option<[Vector2<f64>; 2]> {
    let here = points[seed];
    let mut near: Vec<Vector2<f64>> = buckets
        .within(points, &here, 2.0 * spacing, seed)
        .iter()
        .map(|&j| points[j] - here)
        .collect();
    if near.len() < ring {
        return None;
    }
    near.sort_by(|a, b| a.norm_squared().total_cmp(&b.norm_squared()));
    near.truncate(ring);
    if near[ring - 1].norm() > 2.0 * near[0].norm() {
        return None;
    }
    // Each neighbour has its opposite (perspective makes them differ a little).
    let paired = near
        .iter()
        .all(|v| near.iter().any(|w| (v + w).norm() <= 0.2 * v.norm()));
    if !paired {
        return None;
    }
    // e1: the neighbour nearest the image's +x; e2: the next one turning the lattice's way (the
    // camera sees the sheet from the side its normal points away from, so the image keeps the
    // sheet's sense of turning, and an affine view keeps the ring's order).
    let angle = |d: &Vector2<f64>| d.y.atan2(d.x);
    near.sort_by(|a, b| angle(a).total_cmp(&angle(b)));
    let first =
        (0..ring).min_by(|&i, &j| angle(&near[i]).abs().total_cmp(&angle(&near[j]).abs()))?;
    Some([near[first], near[(first + 1) % ring]])
}

fn grow_from(
    points: &[Point2<f64>],
    buckets: &Buckets,
    kind: PitchKind,
    seed: usize,
    e1: Vector2<f64>,
    e2: Vector2<f64>,
    match_share: f64,
) -> HashMap<(i32, i32), usize> {
    let mut cells: HashMap<(i32, i32), usize> = HashMap::with_capacity(points.len());
    let mut owned = vec![false; points.len()];
    // Each cell with its opening and the local basis it carries on.
    let mut queue = VecDeque::from([((0, 0), seed, (e1, e2))]);
    cells.insert((0, 0), seed);
    owned[seed] = true;
    while let Some(((a, b), index, (b1, b2))) = queue.pop_front() {
        let here = points[index];
        let tolerance = match_share * b1.norm().min(b2.norm());
        for &(da, db) in neighbour_steps(kind) {
            let cell = (a + da, b + db);
            if cells.contains_key(&cell) {
                continue;
            }
            let predicted = here + b1 * f64::from(da) + b2 * f64::from(db);
            let Some(i) = buckets.nearest(points, &predicted, tolerance) else {
                continue;
            };
            if owned[i] {
                continue;
            }
            let measured = points[i] - here;
            // The step just taken measures one basis vector; the other is carried over.
            let next = match (da, db) {
                (1, 0) => (measured, b2),
                (-1, 0) => (-measured, b2),
                (0, 1) => (b1, measured),
                (0, -1) => (b1, -measured),
                _ => (b1, b2),
            };
            cells.insert(cell, i);
            owned[i] = true;
            queue.push_back((cell, i, next));
        }
    }
    cells
}

/// `camera_from_world` of a lattice fit registered on the sheet.
pub fn camera_from_world(fit: &LatticeFit, registration: &Registration) -> Pose {
    let lattice_from_world = registration.world_from_lattice.inverse();
    Pose {
        rotation: fit.camera_from_lattice.rotation * lattice_from_world.rotation,
        translation: fit.camera_from_lattice.rotation * lattice_from_world.translation
            + fit.camera_from_lattice.translation,
    }
}

/// A relative placement of the camera taken onto the one of its lattice's placements nearest
/// `reference`. A relative registration is right up to one of the lattice's own symmetries (a
/// turn about a tube by the lattice's step, and a step along it): of `camera_from_world`
/// composed with each, the one whose axes are nearest the reference's, with its camera centre
/// nearest the reference's in the sheet's plane. Returns it and how far its centre is from the
/// reference's in that plane, mm. Two views of one camera differ by its move between them, a
/// few mm, where the next placement is a pitch away; a centre further than a quarter pitch
/// cannot say which placement is the camera's.
pub fn nearest_placement(
    grid: &SheetGrid,
    camera_from_world: &Pose,
    reference: &Pose,
) -> (Pose, f64) {
    let (world_from_camera, world_from_reference) =
        (camera_from_world.inverse(), reference.inverse());
    let step = turn_step_rad(grid.kind);
    let n_turns = turns(grid.kind).len();
    // The turn about cell (0, 0) that brings the camera's axes nearest the reference's.
    let turn = (0..n_turns)
        .map(|k| Rotation3::from_axis_angle(&Vector3::z_axis(), step * k as f64))
        .min_by(|a, b| {
            let off = |t: &Rotation3<f64>| {
                (t * world_from_camera.rotation * world_from_reference.rotation.inverse()).angle()
            };
            off(a).total_cmp(&off(b))
        })
        .expect("a lattice has turns");
    let origin = Vector3::new(grid.origin_mm.x, grid.origin_mm.y, 0.0);
    let centre = turn * (world_from_camera.translation - origin) + origin;
    // The step of the lattice that brings the centre nearest the reference's.
    let basis = nalgebra::Matrix2::from_columns(&[grid.u_mm, grid.v_mm]);
    let want = (world_from_reference.translation - centre).xy();
    let ab = basis
        .try_inverse()
        .map_or(Vector2::zeros(), |inverse| inverse * want);
    let (a0, b0) = (ab.x.round(), ab.y.round());
    let (off_mm, shift) = (-1..=1)
        .flat_map(|da| (-1..=1).map(move |db| (a0 + f64::from(da), b0 + f64::from(db))))
        .map(|(a, b)| {
            let d = grid.u_mm * a + grid.v_mm * b;
            ((want - d).norm(), d)
        })
        .min_by(|x, y| x.0.total_cmp(&y.0))
        .expect("nine steps");
    let placed = Pose {
        rotation: turn * world_from_camera.rotation,
        translation: centre + Vector3::new(shift.x, shift.y, 0.0),
    };
    (placed.inverse(), off_mm)
}

/// The sheet's tube at an observed cell under a registration.
pub fn tube_at(
    grid: &SheetGrid,
    registration: &Registration,
    a: i32,
    b: i32,
) -> Option<(TubeId, TubeStatus)> {
    let m = turns(grid.kind)[registration.best.turn as usize];
    let (ta, tb) = turn_cell(&m, a, b);
    grid.at(
        registration.best.anchor.0 + ta,
        registration.best.anchor.1 + tb,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tubesheet::{hualong_one, Lattice};
    use crate::Distortion;

    fn camera() -> CameraModel {
        CameraModel::new(
            1293.0,
            1293.0,
            1282.7,
            717.4,
            Distortion::from_slice(&[-0.08, 0.015, 0.0003, -0.0002, 0.0]).unwrap(),
            2560,
            1440,
        )
    }

    /// A relative placement off by a turn and steps of the lattice is taken back onto the
    /// camera's; a camera that moved a few mm between the views is found where it moved to; one
    /// that moved half a pitch is told as too far to say.
    #[test]
    fn a_relative_placement_is_taken_onto_the_lattice_placement_nearest_the_last() {
        for lattice in [
            hualong_one(),
            Lattice {
                kind: PitchKind::Square,
                ..hualong_one()
            },
        ] {
            let sheet = TubeSheet::Lattice(lattice.clone());
            let grid = SheetGrid::new(&sheet).unwrap();
            let truth = looking_up(1400.0, 800.0, 0.3);
            let o = grid.origin_mm;
            let step = turn_step_rad(lattice.kind);
            for (k, (a, b)) in [(1, (2, -1)), (2, (0, 3)), (3, (-4, 1)), (0, (1, 1))] {
                // A symmetry of the lattice: a turn about cell (0, 0) and a step.
                let turn = Rotation3::from_axis_angle(&Vector3::z_axis(), step * f64::from(k));
                let d = grid.u_mm * f64::from(a) + grid.v_mm * f64::from(b);
                let centre = Vector3::new(o.x, o.y, 0.0);
                let symmetry = Pose {
                    rotation: turn,
                    translation: centre - turn * centre + Vector3::new(d.x, d.y, 0.0),
                };
                let relative = truth * symmetry;
                let (placed, off_mm) = nearest_placement(&grid, &relative, &truth);
                assert!(off_mm < 1e-6, "{:?} turn {k}: {off_mm} mm", lattice.kind);
                assert!((placed.inverse().translation - truth.inverse().translation).norm() < 1e-6);
                assert!((placed.rotation * truth.rotation.inverse()).angle() < 1e-7);
                // The camera crept 4 mm and turned 1° between the two views.
                let crept = Pose {
                    rotation: Rotation3::from_euler_angles(0.0, 0.0, 0.0175),
                    translation: Vector3::new(3.0, -2.6, 0.5),
                } * truth;
                let (placed, off_mm) = nearest_placement(&grid, &(crept * symmetry), &truth);
                let moved_mm = (placed.inverse().translation - crept.inverse().translation).norm();
                assert!(
                    moved_mm < 1e-6 && off_mm > 1.0 && off_mm < 0.25 * lattice.pitch_mm,
                    "{moved_mm} mm, {off_mm} mm off"
                );
                // Half a pitch is past telling.
                let far = Pose {
                    rotation: Rotation3::identity(),
                    translation: Vector3::new(0.5 * lattice.pitch_mm, 0.0, 0.0),
                } * truth;
                assert!(
                    nearest_placement(&grid, &(far * symmetry), &truth).1 > 0.25 * lattice.pitch_mm
                );
            }
        }
    }

    /// A camera 1.45 m below the sheet at (x, y), looking up (image x along the sheet's x).
    fn looking_up(x: f64, y: f64, yaw: f64) -> Pose {
        let world_from_camera = Rotation3::from_axis_angle(&Vector3::z_axis(), yaw);
        let rotation = world_from_camera.inverse();
        Pose {
            rotation,
            translation: -(rotation * Vector3::new(x, y, -1450.0)),
        }
    }

    /// Every tube in service the camera sees, as an opening (and the cells without one).
    fn openings(sheet: &TubeSheet, pose: &Pose) -> (Vec<Point2<f64>>, Vec<TubeId>) {
        let cam = camera();
        let mut px = Vec::new();
        let mut ids = Vec::new();
        for t in sheet.tubes() {
            if t.status != TubeStatus::InService {
                continue;
            }
            let Ok(p) =
                cam.project(&pose.transform(&Point3::new(t.centre_mm.x, t.centre_mm.y, 0.0)))
            else {
                continue;
            };
            if p.x >= 0.0 && p.y >= 0.0 && p.x < 2559.0 && p.y < 1439.0 {
                px.push(p);
                ids.push(t.id);
            }
        }
        (px, ids)
    }

    /// Cells the fit predicts without an opening, seen as the sheet has them (what the image
    /// would show: cladding, or a plug).
    fn observed(
        fit: &LatticeFit,
        truth: &dyn Fn(i32, i32) -> Option<TubeStatus>,
    ) -> Vec<ObservedCell> {
        let mut out: Vec<ObservedCell> = fit
            .matched
            .iter()
            .map(|&(a, b, _)| ObservedCell {
                a,
                b,
                seen: CellSeen::Open,
            })
            .collect();
        for &(a, b, _) in &fit.unmatched {
            let seen = match truth(a, b) {
                None => CellSeen::Empty,
                Some(TubeStatus::Plugged) => CellSeen::Plugged,
                Some(TubeStatus::TieRod | TubeStatus::NoTube) => CellSeen::Empty,
                Some(TubeStatus::InService | TubeStatus::Sleeved | TubeStatus::Unusable) => {
                    continue
                }
            };
            out.push(ObservedCell { a, b, seen });
        }
        out
    }

    #[test]
    fn turns_close_on_themselves() {
        for kind in [PitchKind::Triangular, PitchKind::Square] {
            let t = turns(kind);
            let (u, v) = lattice_basis(kind, 1.0);
            let step = std::f64::consts::TAU / t.len() as f64;
            for (k, m) in t.iter().enumerate() {
                // The integer turn is the geometric one.
                let turned = Rotation3::from_axis_angle(&Vector3::z_axis(), step * k as f64);
                for (a, b) in [(1, 0), (0, 1), (2, -1)] {
                    let (ta, tb) = turn_cell(m, a, b);
                    let want = turned * (u * f64::from(a) + v * f64::from(b)).push(0.0);
                    let got = u * f64::from(ta) + v * f64::from(tb);
                    assert!(
                        (want.xy() - got).norm() < 1e-9,
                        "{kind:?} turn {k}: ({a},{b})"
                    );
                }
            }
        }
    }

    #[test]
    fn the_hualong_sheet_is_a_triangular_grid_of_its_tubes() {
        let sheet = TubeSheet::Lattice(hualong_one());
        let grid = SheetGrid::new(&sheet).unwrap();
        assert_eq!(grid.kind, PitchKind::Triangular);
        for t in sheet.tubes().iter().step_by(97) {
            let (a, b) = grid.cell_of(t.id).unwrap();
            assert!(
                (grid.world_mm(a, b) - t.centre_mm).norm() < 1e-6,
                "{}",
                t.id
            );
            assert_eq!(grid.at(a, b), Some((t.id, t.status)));
        }
    }

    #[test]
    fn a_map_with_a_tube_off_its_place_or_two_in_one_cell_is_refused_by_name() {
        let lattice = hualong_one();
        let mut tubes = lattice.tubes();
        tubes.truncate(400);
        let csv = |tubes: &[crate::tubesheet::Tube]| {
            let mut s = String::from("row,col,x_mm,y_mm,status\n");
            for t in tubes {
                s += &format!(
                    "{},{},{},{},in_service\n",
                    t.id.row, t.id.col, t.centre_mm.x, t.centre_mm.y
                );
            }
            s
        };
        let mut off = tubes.clone();
        off[200].centre_mm.x += 9.0;
        let map = crate::tubesheet::TubeMap::from_csv(&csv(&off), 25.0).unwrap();
        let e = SheetGrid::new(&TubeSheet::Map(map))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&off[200].id.to_string()) && e.contains("off its place"),
            "{e}"
        );
        let mut twice = tubes.clone();
        twice[201].centre_mm = twice[202].centre_mm + Vector2::new(1.0, 0.0);
        let map = crate::tubesheet::TubeMap::from_csv(&csv(&twice), 25.0).unwrap();
        let e = SheetGrid::new(&TubeSheet::Map(map))
            .unwrap_err()
            .to_string();
        assert!(e.contains("share one cell"), "{e}");
    }

    #[test]
    fn the_field_seen_whole_registers_absolutely_in_its_true_place() {
        let mut lattice = hualong_one();
        // A few plugged tubes, as a sheet in service has.
        for (row, col) in [(30, 40), (31, 77), (52, 101)] {
            lattice.excluded.insert(TubeId { row, col });
        }
        let sheet = TubeSheet::Lattice(lattice.clone());
        let grid = SheetGrid::new(&sheet).unwrap();
        let truth_pose = looking_up(1400.0, 800.0, 0.003);
        // The camera's leg only: the divider plate hides the other.
        let (px, ids): (Vec<Point2<f64>>, Vec<TubeId>) = {
            let (px, ids) = openings(&sheet, &truth_pose);
            px.into_iter().zip(ids).filter(|(_, id)| id.row > 0).unzip()
        };
        assert!(px.len() > 3000, "{} openings", px.len());
        // Centroid noise of a tenth of a pixel.
        let mut seed = 7u64;
        let noisy: Vec<Point2<f64>> = px
            .iter()
            .map(|p| {
                p + Vector2::new(
                    crate::pose::tests::gauss(&mut seed),
                    crate::pose::tests::gauss(&mut seed),
                ) * 0.1
            })
            .collect();
        let fit = fit_lattice(
            &camera(),
            PitchKind::Triangular,
            25.0,
            &noisy,
            &LatticeOptions::default(),
        )
        .unwrap();
        assert!(
            fit.matched.len() * 100 >= px.len() * 99,
            "{} of {}",
            fit.matched.len(),
            px.len()
        );
        assert!(fit.rms_px < 0.2, "{}", fit.rms_px);
        // What the image shows at the cells without an opening, from the sheet itself (the
        // true placement is unknown to the search).
        let cell_world = |a: i32, b: i32| {
            let lattice_from_camera = fit.camera_from_lattice.inverse();
            // The cell's point seen through the true camera: its tube, if any.
            let p = fit.cell_mm(a, b);
            let cam = fit
                .camera_from_lattice
                .transform(&Point3::new(p.x, p.y, 0.0));
            let world = truth_pose.inverse().transform(&Point3::from(cam));
            let _ = lattice_from_camera;
            Point2::new(world.x, world.y)
        };
        let truth = |a: i32, b: i32| {
            let w = cell_world(a, b);
            if w.y < 0.0 {
                return None;
            }
            let id = sheet.facing(&w).filter(|s| s.distance_mm < 5.0)?.tube;
            sheet.tubes().iter().find(|t| t.id == id).map(|t| t.status)
        };
        let seen = observed(&fit, &truth);
        let reg = register(&grid, &seen, &RegistrationRule::default()).unwrap();
        assert!(
            reg.absolute,
            "margin {} best {:?} runner-up {:?}",
            reg.margin, reg.best, reg.runner_up
        );
        assert_eq!(reg.best.mismatches, 0);
        // Every matched opening is its true tube.
        for &(a, b, i) in &fit.matched {
            assert_eq!(
                tube_at(&grid, &reg, a, b).map(|t| t.0),
                Some(ids[i]),
                "cell ({a},{b})"
            );
        }
        let pose = camera_from_world(&fit, &reg);
        let centre = pose.inverse().translation;
        let truth_centre = truth_pose.inverse().translation;
        assert!(
            (centre - truth_centre).norm() < 2.0,
            "camera at {centre:?}, truly {truth_centre:?}"
        );
    }

    /// A camera far off to the side, aimed across the field: the openings are foreshortened
    /// by up to half along the view and span twice in spacing over the image, so a seed's ring is
    /// not within one typical spacing. The lattice grows from an oblique ring all the same, on
    /// either pitch, every opening in its true cell.
    #[test]
    fn an_oblique_view_grows_the_lattice_from_a_foreshortened_ring() {
        for kind in [PitchKind::Triangular, PitchKind::Square] {
            let sheet = TubeSheet::Lattice(Lattice {
                kind,
                ..hualong_one()
            });
            // 0.6 m below (1400, 500), turned 55 degrees about the image's x axis: aimed 0.86 m
            // along the sheet's y.
            let tilt = Rotation3::from_axis_angle(&Vector3::x_axis(), -55f64.to_radians());
            let rotation = tilt.inverse();
            let pose = Pose {
                rotation,
                translation: -(rotation * Vector3::new(1400.0, 500.0, -600.0)),
            };
            let (px, ids) = openings(&sheet, &pose);
            // The ring of the opening nearest the openings' centre (where the seeds are) reaches
            // well past the typical spacing.
            let centre = px.iter().fold(Vector2::zeros(), |s, p| s + p.coords) / px.len() as f64;
            let middle = (0..px.len())
                .min_by(|&i, &j| {
                    (px[i].coords - centre)
                        .norm()
                        .total_cmp(&(px[j].coords - centre).norm())
                })
                .unwrap();
            let mut ring: Vec<f64> = px
                .iter()
                .map(|q| (q - px[middle]).norm())
                .filter(|d| *d > 0.0)
                .collect();
            ring.sort_by(f64::total_cmp);
            let typical = typical_spacing(&px).unwrap();
            assert!(
                ring[neighbour_steps(kind).len() - 1] > 1.4 * typical,
                "{kind:?}: the ring {:?}, typical {typical:.1} px",
                &ring[..8]
            );
            let fit = fit_lattice(&camera(), kind, 25.0, &px, &LatticeOptions::default()).unwrap();
            assert!(
                fit.matched.len() * 100 >= px.len() * 95,
                "{kind:?}: {} of {}",
                fit.matched.len(),
                px.len()
            );
            assert!(fit.rms_px < 0.05, "{kind:?}: {}", fit.rms_px);
            // One cell per tube and one tube per cell: the fit's cells are the sheet's, moved.
            let cell = |id: TubeId| {
                sheet
                    .tubes()
                    .iter()
                    .find(|t| t.id == id)
                    .map(|t| t.centre_mm)
                    .unwrap()
            };
            let (a0, b0, i0) = fit.matched[0];
            for &(a, b, i) in fit.matched.iter().step_by(13) {
                let step = fit.cell_mm(a, b) - fit.cell_mm(a0, b0);
                let truth = cell(ids[i]) - cell(ids[i0]);
                assert!(
                    (step.norm() - truth.norm()).abs() < 1e-6,
                    "{kind:?}: cell ({a},{b})"
                );
            }
        }
    }

    /// The search's bounds, its order and its cores change nothing: its best two are those of
    /// counting every placement over every cell.
    #[test]
    fn the_search_finds_the_best_two_of_counting_every_placement_in_full() {
        let mut lattice = hualong_one();
        for (row, col) in [(30, 40), (31, 77), (52, 101), (40, 60)] {
            lattice.excluded.insert(TubeId { row, col });
        }
        let sheet = TubeSheet::Lattice(lattice);
        let grid = SheetGrid::new(&sheet).unwrap();
        // A view over the field's edge, in the lattice's own frame: the sheet's cells around a
        // tube five cells in from the edge, turned once, some read wrong (a cover, a glint).
        let mut rows: Vec<i32> = grid.in_service.iter().map(|c| c.1).collect();
        rows.sort_unstable();
        let middle = rows[rows.len() / 2];
        let true_anchor = *grid
            .in_service
            .iter()
            .find(|&&(a, b)| {
                b == middle
                    && grid.at(a - 5, b).is_none()
                    && (-4..=0).all(|d| grid.at(a + d, b).is_some())
            })
            .unwrap();
        let turn = turns(grid.kind)[1];
        let mut seen = Vec::new();
        for a in -12..12 {
            for b in -8..8 {
                let (ta, tb) = turn_cell(&turn, a, b);
                let cell = grid.at(true_anchor.0 + ta, true_anchor.1 + tb);
                let mut what = match cell.map(|c| c.1) {
                    None => CellSeen::Empty,
                    Some(TubeStatus::Plugged) => CellSeen::Plugged,
                    Some(TubeStatus::InService | TubeStatus::Sleeved) => CellSeen::Open,
                    Some(TubeStatus::TieRod | TubeStatus::NoTube) => CellSeen::Empty,
                    Some(TubeStatus::Unusable) => continue,
                };
                if (a * 7 + b * 3).rem_euclid(23) == 0 {
                    what = CellSeen::Empty;
                }
                seen.push(ObservedCell { a, b, seen: what });
            }
        }
        let reg = register(&grid, &seen, &RegistrationRule::default()).unwrap();
        // Every placement counted over every cell, the plain way.
        let code_at = |leg: usize, x: i32, y: i32| -> u8 {
            let (i, j) = (x - grid.min.0, y - grid.min.1);
            if i < 0 || j < 0 || i as usize >= grid.size.0 || j as usize >= grid.size.1 {
                return CODE_NONE;
            }
            grid.codes_seen_from[leg][j as usize * grid.size.0 + i as usize]
        };
        let mut counts: Vec<(u32, u8, (i32, i32))> = Vec::new();
        for (k, m) in turns(grid.kind).iter().enumerate() {
            for &anchor in &grid.in_service {
                let leg = grid.legs[(anchor.1 - grid.min.1) as usize * grid.size.0
                    + (anchor.0 - grid.min.0) as usize] as usize;
                let n = seen
                    .iter()
                    .filter(|c| {
                        let (ta, tb) = turn_cell(m, c.a, c.b);
                        code_at(leg, anchor.0 + ta, anchor.1 + tb) != explaining_code(c.seen)
                    })
                    .count() as u32;
                counts.push((n, k as u8, anchor));
            }
        }
        counts.sort_unstable();
        assert_eq!(
            reg.best.mismatches, counts[0].0,
            "{:?} vs {:?}",
            reg.best, counts[0]
        );
        assert_eq!(
            reg.runner_up.map(|r| r.mismatches),
            Some(counts[1].0),
            "{:?} vs {:?}",
            reg.runner_up,
            counts[1]
        );
        if counts[0].0 < counts[1].0 {
            assert_eq!((reg.best.turn, reg.best.anchor), (counts[0].1, counts[0].2));
        }
        assert_eq!(
            (reg.best.turn, reg.best.anchor),
            (1, true_anchor),
            "{:?}",
            reg.best
        );
    }

    /// The camera is in one leg's chamber: the divider plate hides the other leg, whose cells
    /// the image shows as plain plate. A view across the lane registers in its true place, on
    /// the layout and on a tube map of it (whose lane is inferred from its tubes).
    #[test]
    fn the_divider_hides_the_other_leg() {
        let lattice = hualong_one();
        let layout = TubeSheet::Lattice(lattice.clone());
        let mut csv = String::from("row,col,x_mm,y_mm,status\n");
        for t in lattice.tubes() {
            csv += &format!(
                "{},{},{},{},in_service\n",
                t.id.row, t.id.col, t.centre_mm.x, t.centre_mm.y
            );
        }
        let map = TubeSheet::Map(crate::tubesheet::TubeMap::from_csv(&csv, 25.0).unwrap());
        // Above the lane, on the +y leg, looking across it.
        let truth_pose = looking_up(1400.0, 250.0, 0.003);
        let (px, ids) = openings(&layout, &truth_pose);
        let camera_leg: Vec<Point2<f64>> = px
            .iter()
            .zip(&ids)
            .filter(|(_, id)| id.row > 0)
            .map(|(p, _)| *p)
            .collect();
        let fit = fit_lattice(
            &camera(),
            PitchKind::Triangular,
            25.0,
            &camera_leg,
            &LatticeOptions::default(),
        )
        .unwrap();
        let truth = |a: i32, b: i32| {
            let p = fit.cell_mm(a, b);
            let cam = fit
                .camera_from_lattice
                .transform(&Point3::new(p.x, p.y, 0.0));
            let w = truth_pose.inverse().transform(&Point3::from(cam));
            // Across the lane: the plate, no tube seen.
            if w.y < 0.0 {
                return None;
            }
            let id = layout
                .facing(&Point2::new(w.x, w.y))
                .filter(|s| s.distance_mm < 5.0)?
                .tube;
            layout.tubes().iter().find(|t| t.id == id).map(|t| t.status)
        };
        let seen = observed(&fit, &truth);
        for sheet in [&layout, &map] {
            let grid = SheetGrid::new(sheet).unwrap();
            let reg = register(&grid, &seen, &RegistrationRule::default()).unwrap();
            assert_eq!(reg.best.mismatches, 0, "{:?}", reg.best);
            assert!(reg.absolute, "margin {}", reg.margin);
            let &(a, b, i) = &fit.matched[fit.matched.len() / 2];
            assert_eq!(
                tube_at(&grid, &reg, a, b).map(|t| t.0),
                Some(camera_leg_id(&px, &ids, &camera_leg[i]))
            );
        }
    }

    fn camera_leg_id(px: &[Point2<f64>], ids: &[TubeId], p: &Point2<f64>) -> TubeId {
        ids[px.iter().position(|q| q == p).expect("an opening")]
    }

    #[test]
    fn a_view_inside_the_field_is_only_relative() {
        let sheet = TubeSheet::Lattice(hualong_one());
        let grid = SheetGrid::new(&sheet).unwrap();
        // 300 mm below the middle of the field: no outline, lane or plug in view.
        let pose = {
            let world_from_camera = Rotation3::identity();
            let rotation: Rotation3<f64> = world_from_camera.inverse();
            Pose {
                rotation,
                translation: -(rotation * Vector3::new(1400.0, 700.0, -300.0)),
            }
        };
        let (px, _) = openings(&sheet, &pose);
        let fit = fit_lattice(
            &camera(),
            PitchKind::Triangular,
            25.0,
            &px,
            &LatticeOptions {
                margin_cells: 0,
                ..Default::default()
            },
        )
        .unwrap();
        let seen: Vec<ObservedCell> = fit
            .matched
            .iter()
            .map(|&(a, b, _)| ObservedCell {
                a,
                b,
                seen: CellSeen::Open,
            })
            .collect();
        let reg = register(&grid, &seen, &RegistrationRule::default()).unwrap();
        assert!(!reg.absolute);
        assert_eq!(reg.margin, 0);
    }
}
