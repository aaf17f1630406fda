//! The scene a ray meets: the tube sheet with a hole at every tube as drilled, the divider plate
//! and the channel head's bowl; the robot's body, legs, arm, probe guides and marker plates;
//! hoses; or, for calibration views, a chessboard. Each surface has an id that changes across
//! every edge of the image (tube, cell, part), which the renderer uses to find the pixels that
//! need more samples.

use crate::plan::{FrameState, MarkerPlacement, Session};
use crate::world::TrueSheet;
use nalgebra::{Point2, Point3, Vector2, Vector3};
use sgloc_geometry::tubesheet::TubeId;

/// What a ray hit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hit {
    pub t: f64,
    /// Constant over a region of uniform albedo; different across every edge.
    pub id: u64,
    pub albedo: f32,
    pub point: Point3<f64>,
    pub normal: Vector3<f64>,
    /// The share of the lamp's light the surface sends back as a mirror would (a wet or
    /// polished surface's glint; 0: matte).
    pub gloss: f32,
}

const CLASS_SHIFT: u32 = 56;
const OBJECT_SHIFT: u32 = 24;
/// Class bit set on every surface of a marker plate.
pub const MARKER_CLASS: u64 = 0x80;

fn id(class: u64, object: u64, part: u64) -> u64 {
    (class << CLASS_SHIFT) | ((object & 0xFFFF_FFFF) << OBJECT_SHIFT) | (part & 0xFF_FFFF)
}

/// The class of an id (`MARKER_CLASS` set for markers).
pub fn class_of(id: u64) -> u64 {
    id >> CLASS_SHIFT
}

/// Whether an id is the background's (cladding, bore, tube wall, bowl, divider, calibration
/// wall: classes 1 to 6), not a moving object's.
pub fn is_background(id: u64) -> bool {
    (1..=6).contains(&class_of(id))
}

/// The object number of an id (a marker's plate: its marker id).
pub fn object_of(id: u64) -> u64 {
    (id >> OBJECT_SHIFT) & 0xFFFF_FFFF
}

/// A flat rectangle (or disc) with a texture, seen from either side.
#[derive(Debug, Clone)]
pub struct Plate {
    pub centre: Point3<f64>,
    pub x: Vector3<f64>,
    pub y: Vector3<f64>,
    pub normal: Vector3<f64>,
    pub half_mm: [f64; 2],
    pub round: bool,
    pub texture: Texture,
    pub class: u64,
    pub object: u64,
}

#[derive(Debug, Clone)]
pub enum Texture {
    Uniform(f32),
    /// Square cells, `cols` x `rows`, row-major from the top-left; true = white.
    Cells {
        cols: usize,
        rows: usize,
        white: Vec<bool>,
        white_albedo: f32,
        black_albedo: f32,
    },
}

/// A capsule: a hose.
#[derive(Debug, Clone, Copy)]
pub struct Capsule {
    pub a: Point3<f64>,
    pub b: Point3<f64>,
    pub radius_mm: f64,
    pub albedo: f32,
    pub object: u64,
}

/// What lies behind the foreground objects.
#[derive(Debug, Clone)]
pub enum Background {
    /// The water chamber: tube sheet, divider plate, bowl (boxed: a wall is a few bytes).
    Chamber(Box<Chamber>),
    /// A flat grey wall facing the camera (calibration views).
    Wall { albedo: f32, distance_mm: f64 },
}

#[derive(Debug, Clone)]
pub struct Chamber {
    pub sheet: TrueSheet,
    /// The side of the divider plate the camera is on (+1 or −1 in y).
    pub side: f64,
    /// How the sheet's face looks beyond its tubes: weld crowns, stains, droplets, gloss.
    pub surface: crate::scenario::SurfaceSpec,
}

/// Albedos: what the lamp sees of each material.
pub mod albedo {
    pub const CLADDING: f32 = 0.30;
    pub const TUBE_WALL: f32 = 0.55;
    pub const TUBE_BORE: f32 = 0.03;
    /// A plug welded into a tube's end: bare metal, duller than the tube's wall.
    pub const PLUG: f32 = 0.40;
    pub const BOWL: f32 = 0.22;
    pub const DIVIDER: f32 = 0.35;
    pub const BODY: f32 = 0.50;
    pub const LEG: f32 = 0.42;
    pub const ARM: f32 = 0.60;
    pub const GUIDE: f32 = 0.10;
    pub const HOSE: f32 = 0.12;
    /// A water droplet on the cladding: darker than the dry metal around it.
    pub const DROPLET: f32 = 0.16;
    pub const MARKER_WHITE: f32 = 0.85;
    pub const MARKER_BLACK: f32 = 0.05;
}

#[derive(Debug, Clone)]
pub struct Scene {
    pub plates: Vec<Plate>,
    pub capsules: Vec<Capsule>,
    bounds: Option<(Point3<f64>, Point3<f64>)>,
    pub background: Background,
}

impl Scene {
    pub fn new(plates: Vec<Plate>, capsules: Vec<Capsule>, background: Background) -> Self {
        let mut scene = Self {
            plates,
            capsules,
            bounds: None,
            background,
        };
        scene.bounds = scene.compute_bounds();
        scene
    }

    /// The same scene without its objects: the background alone.
    pub fn background_only(&self) -> Self {
        Self::new(Vec::new(), Vec::new(), self.background.clone())
    }

    /// A number that changes with anything that changes how the background looks.
    pub fn background_key(&self) -> u64 {
        match &self.background {
            Background::Wall {
                albedo,
                distance_mm,
            } => crate::rng::hash(&[1, u64::from(albedo.to_bits()), distance_mm.to_bits()]),
            Background::Chamber(c) => {
                crate::rng::hash(&[2, c.side.to_bits(), c.sheet.key(), c.surface.key()])
            }
        }
    }

    /// Boxes that hold every object in front of the background, each with its object's bit
    /// (`trace_among`): one per plate, and a hose in pieces of at most 100 mm (a long hose
    /// across the view would make one large box).
    pub fn object_boxes(&self) -> Vec<(u64, Point3<f64>, Point3<f64>)> {
        let mut boxes = Vec::new();
        for (k, p) in self.plates.iter().enumerate() {
            // The rectangle's (or disc's) extent along each world axis.
            let reach =
                Vector3::from_fn(|k, _| p.x[k].abs() * p.half_mm[0] + p.y[k].abs() * p.half_mm[1]);
            boxes.push((self.object_bit(k), p.centre - reach, p.centre + reach));
        }
        for (k, c) in self.capsules.iter().enumerate() {
            let bit = self.object_bit(self.plates.len() + k);
            let pieces = ((c.b - c.a).norm() / 100.0).ceil().max(1.0) as usize;
            let r = Vector3::repeat(c.radius_mm);
            for k in 0..pieces {
                let (s0, s1) = (k as f64 / pieces as f64, (k + 1) as f64 / pieces as f64);
                let (a, b) = (c.a + (c.b - c.a) * s0, c.a + (c.b - c.a) * s1);
                boxes.push((bit, a.inf(&b) - r, a.sup(&b) + r));
            }
        }
        boxes
    }

    /// Where a textured plate's colour can change inside a pixel without reaching any of the
    /// pixel's corners: the vertices of its cells where the cells around it are not all one
    /// colour, and its own corners and border (a cell corner poking into a pixel). With
    /// whether the plate is a marker's.
    pub fn colour_vertices(&self) -> Vec<(Point3<f64>, bool)> {
        let mut out = Vec::new();
        for p in &self.plates {
            let Texture::Cells {
                cols, rows, white, ..
            } = &p.texture
            else {
                continue;
            };
            let (cols, rows) = (*cols as isize, *rows as isize);
            let cell = 2.0 * p.half_mm[0] / cols as f64;
            let colour = |i: isize, j: isize| {
                (i >= 0 && j >= 0 && i < cols && j < rows).then(|| white[(j * cols + i) as usize])
            };
            for b in 0..=rows {
                for a in 0..=cols {
                    let around = [
                        colour(a - 1, b - 1),
                        colour(a, b - 1),
                        colour(a - 1, b),
                        colour(a, b),
                    ];
                    if around.iter().all(|c| c.is_some() && *c == around[0]) {
                        continue;
                    }
                    let point = p.centre
                        + p.x * (-p.half_mm[0] + a as f64 * cell)
                        + p.y * (p.half_mm[1] - b as f64 * cell);
                    out.push((point, p.class & MARKER_CLASS != 0));
                }
            }
        }
        out
    }

    /// Object `k`'s bit (plates first, then hoses); beyond 64 objects every bit stands for all.
    fn object_bit(&self, k: usize) -> u64 {
        if self.plates.len() + self.capsules.len() > 64 {
            u64::MAX
        } else {
            1 << k
        }
    }

    /// `trace` among the objects whose bits `among` holds (the others known to be missed).
    pub fn trace_among(&self, o: &Point3<f64>, d: &Vector3<f64>, among: u64) -> Hit {
        // The objects first: the background behind a hit object is never looked up (a tube's
        // bore is the costly part). An object wins only when strictly nearer, as when the
        // background is traced first.
        let mut nearest: Option<Hit> = None;
        if among != 0 {
            if let Some((lo, hi)) = &self.bounds {
                if slab_hit(o, d, lo, hi, f64::INFINITY) {
                    let mut consider = |hit: Option<Hit>| {
                        if let Some(hit) = hit {
                            if nearest.as_ref().is_none_or(|n| hit.t < n.t) {
                                nearest = Some(hit);
                            }
                        }
                    };
                    for (i, plate) in self.plates.iter().enumerate() {
                        if among & self.object_bit(i) != 0 {
                            consider(plate.intersect(o, d, i as u64));
                        }
                    }
                    for (k, c) in self.capsules.iter().enumerate() {
                        if among & self.object_bit(self.plates.len() + k) != 0 {
                            consider(c.intersect(o, d));
                        }
                    }
                }
            }
        }
        let limit = nearest.as_ref().map_or(f64::INFINITY, |n| n.t);
        self.background_hit_within(o, d, limit)
            .or(nearest)
            .expect("the background closes every ray")
    }

    fn compute_bounds(&self) -> Option<(Point3<f64>, Point3<f64>)> {
        let mut lo = Point3::new(f64::INFINITY, f64::INFINITY, f64::INFINITY);
        let mut hi = -lo;
        let mut grow = |p: Point3<f64>, r: f64| {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k] - r);
                hi[k] = hi[k].max(p[k] + r);
            }
        };
        for p in &self.plates {
            grow(p.centre, p.half_mm[0].hypot(p.half_mm[1]) + 1.0);
        }
        for c in &self.capsules {
            grow(c.a, c.radius_mm + 1.0);
            grow(c.b, c.radius_mm + 1.0);
        }
        (lo.x.is_finite()).then_some((lo, hi))
    }

    /// The nearest surface along `o + t·d`, t > 0 (`d` need not be unit).
    pub fn trace(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Hit {
        self.trace_among(o, d, u64::MAX)
    }

    /// The background's surface along the ray when it is at most `limit` away (the chamber
    /// and the wall close every ray, so with no limit there always is one).
    fn background_hit_within(&self, o: &Point3<f64>, d: &Vector3<f64>, limit: f64) -> Option<Hit> {
        match &self.background {
            Background::Wall {
                albedo,
                distance_mm,
            } => {
                let t = distance_mm / d.norm();
                (t <= limit).then(|| Hit {
                    t,
                    id: id(6, 0, 0),
                    albedo: *albedo,
                    point: o + d * t,
                    normal: -d.normalize(),
                    gloss: 0.0,
                })
            }
            Background::Chamber(chamber) => chamber.hit_within(o, d, limit),
        }
    }
}

/// Whether the ray meets the box before `t_max`.
fn slab_hit(
    o: &Point3<f64>,
    d: &Vector3<f64>,
    lo: &Point3<f64>,
    hi: &Point3<f64>,
    t_max: f64,
) -> bool {
    let (mut t0, mut t1) = (0.0f64, t_max);
    for k in 0..3 {
        if d[k].abs() < 1e-15 {
            if o[k] < lo[k] || o[k] > hi[k] {
                return false;
            }
            continue;
        }
        let inv = 1.0 / d[k];
        let (mut a, mut b) = ((lo[k] - o[k]) * inv, (hi[k] - o[k]) * inv);
        if a > b {
            std::mem::swap(&mut a, &mut b);
        }
        t0 = t0.max(a);
        t1 = t1.min(b);
        if t0 > t1 {
            return false;
        }
    }
    true
}

impl Plate {
    fn intersect(&self, o: &Point3<f64>, d: &Vector3<f64>, index: u64) -> Option<Hit> {
        let denom = d.dot(&self.normal);
        if denom.abs() < 1e-12 {
            return None;
        }
        let t = (self.centre - o).dot(&self.normal) / denom;
        if t <= 1e-9 {
            return None;
        }
        let q = o + d * t;
        let r = q - self.centre;
        let (a, b) = (r.dot(&self.x), r.dot(&self.y));
        let inside = if self.round {
            a * a + b * b <= self.half_mm[0] * self.half_mm[0]
        } else {
            a.abs() <= self.half_mm[0] && b.abs() <= self.half_mm[1]
        };
        if !inside {
            return None;
        }
        let normal = if denom < 0.0 {
            self.normal
        } else {
            -self.normal
        };
        let object = if self.class & MARKER_CLASS != 0 {
            self.object
        } else {
            index
        };
        let (part, albedo) = match &self.texture {
            Texture::Uniform(albedo) => (0, *albedo),
            Texture::Cells {
                cols,
                rows,
                white,
                white_albedo,
                black_albedo,
            } => {
                let cell = 2.0 * self.half_mm[0] / *cols as f64;
                let i = (((a + self.half_mm[0]) / cell).floor() as isize)
                    .clamp(0, *cols as isize - 1) as usize;
                let j = (((self.half_mm[1] - b) / cell).floor() as isize)
                    .clamp(0, *rows as isize - 1) as usize;
                let is_white = white[j * cols + i];
                // A surface per colour, not per cell: only a change of colour is an edge to sample.
                (
                    1 + u64::from(is_white),
                    if is_white {
                        *white_albedo
                    } else {
                        *black_albedo
                    },
                )
            }
        };
        Some(Hit {
            t,
            id: id(self.class, object, part),
            albedo,
            point: q,
            normal,
            gloss: 0.0,
        })
    }
}

impl Capsule {
    fn intersect(&self, o: &Point3<f64>, d: &Vector3<f64>) -> Option<Hit> {
        let axis = self.b - self.a;
        let len2 = axis.norm_squared();
        let r2 = self.radius_mm * self.radius_mm;
        let mut best: Option<(f64, Vector3<f64>)> = None;
        // The cylinder body.
        let oa = o - self.a;
        let (dd, da, oad) = (d.dot(d), d.dot(&axis), oa.dot(&axis));
        let a = dd * len2 - da * da;
        let b = len2 * oa.dot(d) - oad * da;
        let c = len2 * oa.dot(&oa) - oad * oad - r2 * len2;
        if a.abs() > 1e-12 {
            let disc = b * b - a * c;
            if disc >= 0.0 {
                let t = (-b - disc.sqrt()) / a;
                let s = oad + t * da;
                if t > 1e-9 && s > 0.0 && s < len2 {
                    let p = o + d * t;
                    let foot = self.a + axis * (s / len2);
                    best = Some((t, (p - foot).normalize()));
                }
            }
        }
        // The rounded ends.
        for centre in [self.a, self.b] {
            let oc = o - centre;
            let (bb, cc) = (oc.dot(d), oc.dot(&oc) - r2);
            let disc = bb * bb - dd * cc;
            if disc >= 0.0 {
                let t = (-bb - disc.sqrt()) / dd;
                if t > 1e-9 && best.is_none_or(|(bt, _)| t < bt) {
                    best = Some((t, (o + d * t - centre).normalize()));
                }
            }
        }
        best.map(|(t, normal)| Hit {
            t,
            id: id(7, self.object, 0),
            albedo: self.albedo,
            point: o + d * t,
            normal,
            gloss: 0.0,
        })
    }
}

impl Chamber {
    /// The nearest of the bowl, the sheet and the divider along the ray, when it is at most
    /// `limit` away; the sheet's tubes are looked up only for a sheet that is.
    fn hit_within(&self, o: &Point3<f64>, d: &Vector3<f64>, limit: f64) -> Option<Hit> {
        let sheet = &self.sheet;
        let c = sheet.centre();
        let radius = sheet.shell_radius_mm;
        let face_y = sheet.lane_y_mm() + self.side * sheet.divider_half_thickness_mm;
        // The bowl: a hemisphere about the sheet's centre; the camera is inside it.
        let centre = Point3::new(c.x, c.y, 0.0);
        let oc = o - centre;
        let (a, b, cc) = (d.dot(d), oc.dot(d), oc.dot(&oc) - radius * radius);
        let disc = (b * b - a * cc).max(0.0);
        let t_bowl = (-b + disc.sqrt()) / a;
        enum Surface {
            Bowl,
            Sheet,
            Divider,
        }
        let mut best = (t_bowl, Surface::Bowl);
        if d.z > 1e-12 {
            let t = -o.z / d.z;
            let p = o + d * t;
            if t > 0.0 && t <= best.0 && (p.y - face_y) * self.side >= 0.0 {
                best = (t, Surface::Sheet);
            }
        }
        if d.y.abs() > 1e-12 {
            let t = (face_y - o.y) / d.y;
            if t > 0.0 && t < best.0 && (o + d * t).z < 0.0 {
                best = (t, Surface::Divider);
            }
        }
        let (t, surface) = best;
        if t > limit {
            return None;
        }
        let p = o + d * t;
        Some(match surface {
            Surface::Bowl => Hit {
                t,
                id: id(4, 0, 0),
                albedo: albedo::BOWL,
                point: p,
                normal: (centre - p).normalize(),
                gloss: 0.0,
            },
            Surface::Sheet => self
                .proud_plug_hit(o, d, t)
                .unwrap_or_else(|| self.sheet_hit(t, p)),
            Surface::Divider => Hit {
                t,
                id: id(5, 0, 0),
                albedo: albedo::DIVIDER,
                point: p,
                normal: Vector3::new(0.0, self.side, 0.0),
                gloss: 0.0,
            },
        })
    }

    /// A plug's head standing `plug_proud_mm` out of the sheet, or its side, in front of the
    /// sheet the ray meets after `t` (upwards: `d.z > 0`). The side is looked for where the ray
    /// is halfway up it and at the sheet: its path across the plug's height is a few mm, and
    /// only a chord at the very edge of the plug slips between the two.
    fn proud_plug_hit(&self, o: &Point3<f64>, d: &Vector3<f64>, t: f64) -> Option<Hit> {
        let (h, f) = (self.surface.plug_proud_mm, &self.surface);
        if h <= 0.0 || self.sheet.plugged.is_empty() {
            return None;
        }
        let radius = self.sheet.tube_inner_radius_mm;
        let plug_at = |q: &Point3<f64>| {
            self.tube_at(&Point2::new(q.x, q.y))
                .filter(|&(_, r, plugged, _)| plugged && r < radius)
        };
        let t_head = (-h - o.z) / d.z;
        if t_head > 0.0 {
            let q = o + d * t_head;
            if let Some((tube, ..)) = plug_at(&q) {
                return Some(Hit {
                    t: t_head,
                    id: id(2, tube_key(tube), 1),
                    albedo: f.plug_albedo,
                    point: q,
                    normal: -Vector3::z(),
                    gloss: f.plug_gloss,
                });
            }
        }
        let (sample, (tube, r, _, towards)) = [o + d * (0.5 * (t + t_head.max(0.0))), o + d * t]
            .into_iter()
            .find_map(|q| plug_at(&q).map(|hit| (q, hit)))?;
        // Where the ray enters the plug's cylinder: back along it from inside to the radius.
        let centre = Point2::new(sample.x, sample.y) - towards * r;
        let (from, along) = (Point2::new(o.x, o.y) - centre, Vector2::new(d.x, d.y));
        let (a, b, c) = (
            along.norm_squared(),
            from.dot(&along),
            from.norm_squared() - radius * radius,
        );
        let enters = if a > 1e-12 {
            (-b - (b * b - a * c).max(0.0).sqrt()) / a
        } else {
            t
        };
        let enters = enters.clamp(t_head.max(0.0), t);
        let entry = o + d * enters;
        let normal = Vector3::new(entry.x - centre.x, entry.y - centre.y, 0.0)
            .try_normalize(1e-12)
            .unwrap_or(-Vector3::z());
        Some(Hit {
            t: enters,
            id: id(2, tube_key(tube), 2),
            albedo: f.plug_albedo,
            point: entry,
            normal,
            gloss: f.plug_gloss,
        })
    }

    /// The sheet's face at `p` (z = 0): a tube bore (or the plug in it), a tube wall, or the
    /// cladding.
    fn sheet_hit(&self, t: f64, p: Point3<f64>) -> Hit {
        let flat = -Vector3::z();
        let f = &self.surface;
        let (outer, inner) = (
            self.sheet.tube_outer_radius_mm,
            self.sheet.tube_inner_radius_mm,
        );
        let on = Point2::new(p.x, p.y);
        let (surface, object, part, albedo, gloss, normal) = match self.tube_at(&on) {
            Some((tube, r, true, _)) if r < inner => {
                (2, tube_key(tube), 1, f.plug_albedo, f.plug_gloss, flat)
            }
            Some((tube, r, false, _)) if r < inner => {
                (2, tube_key(tube), 0, albedo::TUBE_BORE, 0.0, flat)
            }
            Some((tube, r, _, _)) if r < outer => {
                (3, tube_key(tube), 0, albedo::TUBE_WALL, f.gloss, flat)
            }
            Some((tube, r, _, towards)) => {
                // The weld crown: a bead around the tube's end, its face sloping down to the
                // cladding on either side (lit unevenly by a lamp to one side), each weld a
                // little brighter or duller than the next.
                let across = (r - outer) / f.weld_crown_mm;
                let slope = 0.8 * (std::f64::consts::PI * across).cos();
                let normal = (flat + Vector3::new(towards.x, towards.y, 0.0) * slope).normalize();
                let spread = 1.0
                    + 0.25
                        * (2.0 * crate::rng::unit(crate::rng::hash(&[tube_key(tube), 0xC0])) - 1.0);
                (
                    3,
                    tube_key(tube),
                    1,
                    (f.weld_crown_albedo as f64 * spread) as f32,
                    f.gloss,
                    normal,
                )
            }
            None => match f.droplet_at(&on) {
                Some(k) => (
                    1,
                    0,
                    1 + (k & 0xFF_FFFE),
                    albedo::DROPLET,
                    f.droplet_gloss,
                    flat,
                ),
                None => (
                    1,
                    0,
                    0,
                    (albedo::CLADDING as f64 * f.stain(&on)) as f32,
                    f.gloss,
                    flat,
                ),
            },
        };
        Hit {
            t,
            id: id(surface, object, part),
            albedo,
            point: p,
            normal,
            gloss,
        }
    }

    /// The drilled tube whose true centre is nearest to `p`, the distance, whether it is
    /// plugged and the unit direction from its centre, when that is within a tube's outer
    /// radius and its weld crown.
    fn tube_at(&self, p: &Point2<f64>) -> Option<(TubeId, f64, bool, nalgebra::Vector2<f64>)> {
        let l = &self.sheet.lattice;
        let tubes = self.sheet.tubes();
        let ((dx, dy, shift), (s, cth)) = (tubes.spacing, tubes.sin_cos);
        let (vx, vy) = (p.x - l.origin_mm[0], p.y - l.origin_mm[1]);
        let (lx, ly) = (cth * vx + s * vy, -s * vx + cth * vy);
        let c0 = nearest_integer(lx / dx);
        let mut nearest: Option<(f64, i32, i32)> = None;
        for c in c0 - 1..=c0 + 1 {
            let odd = c.rem_euclid(2) as f64;
            let r = nearest_integer((ly - odd * shift) / dy);
            let (ex, ey) = (lx - c as f64 * dx, ly - (r as f64 * dy + odd * shift));
            let d2 = ex * ex + ey * ey;
            if nearest.is_none_or(|(b, _, _)| d2 < b) {
                nearest = Some((d2, r, c));
            }
        }
        let (d2, r, c) = nearest?;
        let outer = self.sheet.tube_outer_radius_mm + self.surface.weld_crown_mm;
        let reach = outer + 4.0 * self.sheet.sigma_mm + 0.5;
        if d2 > reach * reach {
            return None;
        }
        let tube = TubeId {
            row: r + l.first_row,
            col: c + l.first_col,
        };
        let cell = match tubes.get(r, c) {
            Some(known) => known?,
            None => crate::world::TubeCell {
                centre: self.sheet.true_centre(tube),
                plugged: self.sheet.drilled(tube)?,
            },
        };
        let from_centre = p - cell.centre;
        let distance = from_centre.norm();
        (distance < outer).then(|| {
            (
                tube,
                distance,
                cell.plugged,
                from_centre / distance.max(1e-9),
            )
        })
    }
}

/// `x.round() as i32` without the library call `round` is on a CPU baseline without SSE4.1
/// (a tube lookup makes four per ray); ties may go either way, which the nearest-centre
/// search after it does not mind.
fn nearest_integer(x: f64) -> i32 {
    let y = x + 0.5;
    let t = y as i32;
    t - i32::from((t as f64) > y)
}

fn tube_key(t: TubeId) -> u64 {
    ((t.row as u32 as u64) << 16) ^ (t.col as u32 as u64)
}

/// A marker's cells: its bits from OpenCV's dictionary (`marker_bits`, row-major, true =
/// white, including the black border) framed by one cell of white quiet zone.
pub fn marker_texture(bits: &[bool], bits_side: usize) -> Texture {
    let n = bits_side + 2;
    let mut white = vec![true; n * n];
    for j in 0..bits_side {
        for i in 0..bits_side {
            white[(j + 1) * n + (i + 1)] = bits[j * bits_side + i];
        }
    }
    Texture::Cells {
        cols: n,
        rows: n,
        white,
        white_albedo: albedo::MARKER_WHITE,
        black_albedo: albedo::MARKER_BLACK,
    }
}

/// A chessboard of `inner` corners (cols, rows) and `square_mm` squares with a one-square white
/// margin, centred on `centre` with the given axes (x along its rows, y towards its top).
pub fn chessboard_plate(
    centre: Point3<f64>,
    x: Vector3<f64>,
    y: Vector3<f64>,
    inner: [u32; 2],
    square_mm: f64,
) -> Plate {
    let (cols, rows) = (inner[0] as usize + 3, inner[1] as usize + 3);
    let mut white = vec![true; cols * rows];
    for j in 1..rows - 1 {
        for i in 1..cols - 1 {
            white[j * cols + i] = (i + j) % 2 == 1;
        }
    }
    Plate {
        centre,
        x,
        y,
        normal: x.cross(&y),
        half_mm: [cols as f64 * square_mm / 2.0, rows as f64 * square_mm / 2.0],
        round: false,
        texture: Texture::Cells {
            cols,
            rows,
            white,
            white_albedo: 0.8,
            black_albedo: 0.05,
        },
        class: 0x30,
        object: 0,
    }
}

/// A horizontal rectangle (normal −z, towards the camera) at height `z`.
fn flat(centre: Point2<f64>, z: f64, yaw: f64, half: [f64; 2], albedo: f32, class: u64) -> Plate {
    let x = Vector3::new(yaw.cos(), yaw.sin(), 0.0);
    let normal = -Vector3::z();
    Plate {
        centre: Point3::new(centre.x, centre.y, z),
        x,
        y: normal.cross(&x),
        normal,
        half_mm: half,
        round: false,
        texture: Texture::Uniform(albedo),
        class,
        object: 0,
    }
}

/// Heights of the robot's parts below the sheet, mm (the markers are lowest, so nothing of the
/// robot hides them from a camera below).
pub const BODY_Z_MM: f64 = -45.0;
pub const LEG_Z_MM: f64 = -50.0;
pub const ARM_Z_MM: f64 = -55.0;
pub const GUIDE_Z_MM: f64 = -57.0;
/// Body plate half sizes, mm.
pub const BODY_HALF_MM: [f64; 2] = [165.0, 55.0];

/// The chamber and the robot at frame `f`. `marker_bits(marker_id)` gives each marker's cells.
pub fn chamber_scene(
    session: &Session,
    f: &FrameState,
    marker_bits: &dyn Fn(u32) -> Texture,
) -> Scene {
    let world = &session.world;
    let robot = &world.robot;
    let mut plates = Vec::new();
    plates.push(flat(
        f.body.centre_mm,
        BODY_Z_MM,
        f.body.heading_rad,
        BODY_HALF_MM,
        albedo::BODY,
        16,
    ));
    for (leg, joints) in robot.legs.iter().zip(&f.leg_joints_rad) {
        let mut angle = f.body.heading_rad + leg.base_angle_deg.to_radians();
        let mut p = f
            .body
            .to_world(&Point2::new(leg.base_mm[0], leg.base_mm[1]));
        for (theta, length) in joints.iter().zip(&leg.link_lengths_mm) {
            angle += theta;
            let next = p + nalgebra::Vector2::new(angle.cos(), angle.sin()) * *length;
            let mid = Point2::from((p.coords + next.coords) / 2.0);
            plates.push(flat(
                mid,
                LEG_Z_MM,
                angle,
                [length / 2.0 + 12.0, 12.0],
                albedo::LEG,
                17,
            ));
            p = next;
        }
    }
    let arm = &robot.arm;
    let mut angle = f.body.heading_rad;
    let mut p = f
        .body
        .to_world(&Point2::new(arm.base_mm[0], arm.base_mm[1]));
    for (theta, length) in f.arm_joints_rad.iter().take(2).zip(arm.link_lengths_mm) {
        angle += theta;
        let next = p + nalgebra::Vector2::new(angle.cos(), angle.sin()) * length;
        let mid = Point2::from((p.coords + next.coords) / 2.0);
        plates.push(flat(
            mid,
            ARM_Z_MM,
            angle,
            [length / 2.0 + 10.0, 10.0],
            albedo::ARM,
            18,
        ));
        p = next;
    }
    for g in arm.guides(f.arm_joints_rad) {
        let mut disc = flat(
            f.body.to_world(&g),
            GUIDE_Z_MM,
            0.0,
            [8.0, 8.0],
            albedo::GUIDE,
            19,
        );
        disc.round = true;
        plates.push(disc);
    }
    for m in session.markers(f) {
        plates.push(marker_plate(&m, marker_bits(m.marker_id)));
    }
    let capsules = session
        .hoses(f)
        .into_iter()
        .enumerate()
        .map(|(i, h)| Capsule {
            a: h.a,
            b: h.b,
            radius_mm: h.radius_mm,
            albedo: albedo::HOSE,
            object: i as u64,
        })
        .collect();
    let camera_y = world.camera.position_mm.y;
    let side = if camera_y >= world.sheet.lane_y_mm() {
        1.0
    } else {
        -1.0
    };
    let surface = session.scenario.sheet.surface.clone();
    Scene::new(
        plates,
        capsules,
        Background::Chamber(Box::new(Chamber {
            sheet: world.sheet.clone(),
            side,
            surface,
        })),
    )
}

/// A marker's plate: the black square of `size_mm` plus one cell of white quiet zone around it.
pub fn marker_plate(m: &MarkerPlacement, texture: Texture) -> Plate {
    let n = match &texture {
        Texture::Cells { cols, .. } => *cols,
        Texture::Uniform(_) => 1,
    };
    let cell = m.size_mm / (n as f64 - 2.0).max(1.0);
    let half = cell * n as f64 / 2.0;
    Plate {
        centre: m.centre,
        x: m.x,
        y: m.y,
        normal: m.normal,
        half_mm: [half, half],
        round: false,
        texture,
        class: 0x20 | MARKER_CLASS,
        object: m.marker_id as u64,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scenario::Scenario;

    #[test]
    fn rays_find_tubes_markers_and_hoses() {
        let scenario = Scenario::parse(
            "[[path]]\ncols = 4\n[[faults]]\nkind = \"cable\"\nclaws = [2]\ncycles = [1]\n",
            "t",
        )
        .unwrap();
        let session = Session::plan(&scenario).unwrap();
        let bits = |_id: u32| marker_texture(&[false; 36], 6);
        let install = &session.frames[0];
        let scene = chamber_scene(&session, install, &bits);
        let o = session.world.camera.position_mm;
        // Straight at a tube centre far from the robot: its bore.
        let tube = TubeId { row: 30, col: 120 };
        let c = session.world.sheet.true_centre(tube);
        let hit = scene.trace(&o, &(Point3::new(c.x, c.y, 0.0) - o));
        assert_eq!(class_of(hit.id), 2);
        assert!((hit.point.z).abs() < 1e-9);
        // Just outside the wall: cladding.
        let off = Point3::new(c.x + 9.5, c.y, 0.0);
        assert_eq!(class_of(scene.trace(&o, &(off - o)).id), 1);
        // At a marker's centre: the marker, in front of the leg and body.
        let m = session.marker(install, 3);
        let hit = scene.trace(&o, &(m.centre - o));
        assert_eq!(class_of(hit.id) & MARKER_CLASS, MARKER_CLASS);
        assert_eq!(object_of(hit.id), 2);
        // In cycle 1 a hose hangs between the camera and marker 1 (claw 2).
        let f = session.frames.iter().find(|f| f.cycle == 1).unwrap();
        let scene = chamber_scene(&session, f, &bits);
        let m = session.marker(f, 2);
        assert_eq!(class_of(scene.trace(&o, &(m.centre - o)).id), 7);
        // Away from the sheet, towards the wall: the bowl.
        assert_eq!(
            class_of(scene.trace(&o, &Vector3::new(1.0, 0.0, 0.05)).id),
            4
        );
        // Towards the divider plate (y = 25 mm face).
        let hit = scene.trace(&o, &Vector3::new(0.0, -1.0, 0.1));
        assert_eq!(class_of(hit.id), 5);
        assert!((hit.point.y - 25.0).abs() < 1e-9);
    }

    /// What a real sheet shows besides its tubes: a weld crown around each tube end (its own
    /// surface, sloped), stains that vary the cladding, droplets on it, and the wet metal's
    /// glint; none of it by default, and a bad value refused naming its field.
    #[test]
    fn the_sheet_surface_draws_crowns_stains_droplets_and_glints() {
        let plain = Scenario::parse("", "t").unwrap();
        let rough = Scenario::parse(
            "[sheet.surface]\nweld_crown_mm = 1.5\nstain_contrast = 0.4\ndroplets_per_m2 = 2000.0\ngloss = 0.8\nseed = 3\n",
            "t",
        )
        .unwrap();
        let scene_of = |scenario: &Scenario| {
            let session = Session::plan(scenario).unwrap();
            let scene = chamber_scene(&session, &session.frames[0], &|_| {
                marker_texture(&[false; 36], 6)
            });
            (scene, session.world.camera.position_mm)
        };
        let ((rough_scene, o), (plain_scene, _)) = (scene_of(&rough), scene_of(&plain));
        let trace_at =
            |scene: &Scene, p: Point2<f64>| scene.trace(&o, &(Point3::new(p.x, p.y, 0.0) - o));
        let session = Session::plan(&rough).unwrap();
        let c = session
            .world
            .sheet
            .true_centre(TubeId { row: 30, col: 120 });
        let outer = session.world.sheet.tube_outer_radius_mm;
        // Just past the tube's outer radius: the crown, a surface of its own, sloped.
        let crown = trace_at(&rough_scene, Point2::new(c.x + outer + 0.3, c.y));
        assert_eq!((class_of(crown.id), crown.id & 0xFF_FFFF), (3, 1));
        assert!(crown.normal.x.abs() > 0.1, "{:?}", crown.normal);
        let bare = trace_at(&plain_scene, Point2::new(c.x + outer + 0.3, c.y));
        assert_eq!(
            (class_of(bare.id), bare.albedo, bare.gloss),
            (1, albedo::CLADDING, 0.0)
        );
        // The cladding varies from place to place, and glints.
        let surface = &rough.sheet.surface;
        let levels: Vec<f64> = (0..20)
            .map(|k| surface.stain(&Point2::new(f64::from(k) * 37.0, 500.0)))
            .collect();
        let (lo, hi) = levels
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
        assert!(
            lo < 0.95 && hi > 1.05 && lo >= 0.6 && hi <= 1.4,
            "{lo} {hi}"
        );
        // A droplet: found by its cell, drawn as a surface of its own.
        let droplet = (0..400)
            .flat_map(|i| {
                (0..400).map(move |j| {
                    Point2::new(1000.0 + f64::from(i) * 0.5, 300.0 + f64::from(j) * 0.5)
                })
            })
            .find(|p| {
                surface.droplet_at(p).is_some()
                    && trace_at(&plain_scene, *p).id == bare.id
                    && class_of(trace_at(&rough_scene, *p).id) == 1
            })
            .expect("a droplet on the cladding of a 200 mm square at 2000 a square metre");
        let wet = trace_at(&rough_scene, droplet);
        assert_eq!((class_of(wet.id), wet.albedo), (1, albedo::DROPLET));
        assert_ne!(wet.id, bare.id, "a droplet's edge is an edge");
        assert!(crown.gloss > 0.0 && wet.gloss > 0.0);
        assert!(
            Scenario::parse("[sheet.surface]\nweld_crown_mm = 5.0\n", "t")
                .unwrap_err()
                .to_string()
                .contains("sheet.surface.weld_crown_mm")
        );
    }

    /// A scenario's tube map: its plugged tube is drawn with a plug in its bore, a tube it does
    /// not list is plain sheet, neither can hold a claw, and a map whose tube is off the layout
    /// is refused naming the file and the tube.
    #[test]
    fn a_tube_map_plugs_tubes_and_is_checked_against_the_layout() {
        let dir = std::env::temp_dir().join(format!("sgloc-tube-map-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let layout = sgloc_geometry::tubesheet::hualong_one();
        let (plugged, missing) = (TubeId { row: 30, col: 120 }, TubeId { row: 31, col: 120 });
        let mut csv = String::from("row,col,x_mm,y_mm,status\n");
        for t in layout.tubes().iter().filter(|t| t.id != missing) {
            let status = if t.id == plugged { "plugged" } else { "ok" };
            csv += &format!(
                "{},{},{:.4},{:.4},{status}\n",
                t.id.row, t.id.col, t.centre_mm.x, t.centre_mm.y
            );
        }
        std::fs::write(dir.join("map.csv"), &csv).unwrap();
        let origin = dir.join("scene.toml").display().to_string();
        let scenario =
            Scenario::parse("[sheet]\nmap = \"map.csv\"\n[[path]]\ncols = 4\n", &origin).unwrap();
        let session = Session::plan(&scenario).unwrap();
        let scene = chamber_scene(&session, &session.frames[0], &|_| {
            marker_texture(&[false; 36], 6)
        });
        let o = session.world.camera.position_mm;
        let at = |t: TubeId| {
            let c = session.world.sheet.true_centre(t);
            scene.trace(&o, &(Point3::new(c.x, c.y, 0.0) - o))
        };
        let plug = at(plugged);
        assert_eq!(
            (class_of(plug.id), plug.id & 0xFF_FFFF, plug.albedo),
            (2, 1, albedo::PLUG),
            "the plugged tube's centre"
        );
        assert_eq!(
            class_of(at(missing).id),
            1,
            "a tube the map does not list is plain sheet"
        );
        assert_eq!(
            class_of(at(TubeId { row: 32, col: 120 }).id),
            2,
            "an open tube's bore"
        );
        assert!(
            !session.world.sheet.lattice.is_usable(plugged)
                && !session.world.sheet.lattice.is_usable(missing)
        );
        // A claw installed in the plugged tube.
        let e = Scenario::parse("[sheet]\nmap = \"map.csv\"\n[install]\ntubes = [[30, 120], [30, 102], [25, 102], [25, 120]]\n[[path]]\ncols = 4\n", &origin)
            .and_then(|s| Session::plan(&s).map(|_| ()))
            .unwrap_err();
        assert!(format!("{e:#}").contains("R30C120"), "{e:#}");
        // A tube 2 mm off its place.
        let t = layout.tubes()[10];
        let moved = csv.replace(
            &format!("{},{},{:.4},", t.id.row, t.id.col, t.centre_mm.x),
            &format!("{},{},{:.4},", t.id.row, t.id.col, t.centre_mm.x + 2.0),
        );
        std::fs::write(dir.join("moved.csv"), moved).unwrap();
        let e = format!(
            "{:#}",
            Scenario::parse("[sheet]\nmap = \"moved.csv\"\n", &origin).unwrap_err()
        );
        assert!(
            e.contains("moved.csv") && e.contains(&t.id.to_string()) && e.contains("sheet.map"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A stay's cell (a tube map leaving the tube out) where the arm would aim its second
    /// guide: the plan aims the pair at the nearest two tubes that are there instead, each
    /// guide on its tube's axis.
    #[test]
    fn the_guides_are_not_aimed_at_a_stays_cell() {
        let dir = std::env::temp_dir().join(format!("sgloc-stay-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let origin = dir.join("scene.toml").display().to_string();
        let plan = |left_out: Option<TubeId>| {
            let mut csv = String::from("row,col,x_mm,y_mm,status\n");
            for t in sgloc_geometry::tubesheet::hualong_one()
                .tubes()
                .iter()
                .filter(|t| Some(t.id) != left_out)
            {
                csv += &format!(
                    "{},{},{:.4},{:.4},ok\n",
                    t.id.row, t.id.col, t.centre_mm.x, t.centre_mm.y
                );
            }
            std::fs::write(dir.join("map.csv"), &csv).unwrap();
            Session::plan(
                &Scenario::parse("[sheet]\nmap = \"map.csv\"\n[[path]]\ncols = 4\n", &origin)
                    .unwrap(),
            )
            .unwrap()
        };
        let before = plan(None).frames[0].guide_tubes;
        let session = plan(Some(before[1]));
        let f = &session.frames[0];
        assert!(!f.guide_tubes.contains(&before[1]), "{:?}", f.guide_tubes);
        let guides = session
            .world
            .robot
            .arm
            .guides(f.arm_joints_rad)
            .map(|g| f.body.to_world(&g));
        for (g, t) in guides.iter().zip(&f.guide_tubes) {
            assert!(
                (g - session.world.sheet.true_centre(*t)).norm() < 0.5,
                "a guide off tube {t}"
            );
        }
        std::fs::remove_dir_all(&dir).ok();
    }

    /// A plug standing 8 mm proud, seen 45 degrees off its axis: the ray to its centre on the
    /// sheet meets its side, the ray to its head's centre the head, and the cladding just
    /// behind it (the tube's end 8.2 mm on, away from the camera) is hidden by the head; flush,
    /// the same rays meet the plug's face and the tube's end.
    #[test]
    fn a_proud_plug_shows_its_head_off_the_bore_and_hides_the_sheet_behind_it() {
        let dir = std::env::temp_dir().join(format!("sgloc-proud-plug-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let plugged = TubeId { row: 30, col: 120 };
        let mut csv = String::from("row,col,x_mm,y_mm,status\n");
        for t in sgloc_geometry::tubesheet::hualong_one().tubes() {
            let status = if t.id == plugged { "plugged" } else { "ok" };
            csv += &format!(
                "{},{},{:.4},{:.4},{status}\n",
                t.id.row, t.id.col, t.centre_mm.x, t.centre_mm.y
            );
        }
        std::fs::write(dir.join("map.csv"), &csv).unwrap();
        let origin = dir.join("scene.toml").display().to_string();
        let trace = |proud: f64, aim: &dyn Fn(Point2<f64>) -> Point3<f64>| {
            let text = format!("[sheet]\nmap = \"map.csv\"\n[sheet.surface]\nplug_proud_mm = {proud}\n[[path]]\ncols = 4\n");
            let session = Session::plan(&Scenario::parse(&text, &origin).unwrap()).unwrap();
            let scene = chamber_scene(&session, &session.frames[0], &|_| {
                marker_texture(&[false; 36], 6)
            });
            let c = session.world.sheet.true_centre(plugged);
            // 600 mm below and 600 mm along -x of the plug: 45 degrees off its axis.
            let o = Point3::new(c.x - 600.0, c.y, -600.0);
            scene.trace(&o, &(aim(c) - o))
        };
        let centre = |c: Point2<f64>| Point3::new(c.x, c.y, 0.0);
        let head = |c: Point2<f64>| Point3::new(c.x, c.y, -8.0);
        let behind = |c: Point2<f64>| Point3::new(c.x + 8.2, c.y, 0.0);
        let part = |h: &Hit| (class_of(h.id), h.id & 0xFF_FFFF);
        // Proud: the side (part 2) facing the camera, the head (part 1) at its height.
        let side = trace(8.0, &centre);
        assert_eq!(part(&side), (2, 2), "{side:?}");
        assert!(
            side.normal.x < -0.99 && (-8.0..0.0).contains(&side.point.z),
            "{side:?}"
        );
        let top = trace(8.0, &head);
        assert_eq!(part(&top), (2, 1));
        assert!((top.point.z + 8.0).abs() < 1e-9 && top.albedo == albedo::PLUG);
        assert_eq!(
            part(&trace(8.0, &behind)),
            (2, 1),
            "the head hides the sheet behind it"
        );
        // Flush: the plug's face on the sheet, and the tube's end behind it.
        let face = trace(0.0, &centre);
        assert_eq!(part(&face), (2, 1));
        assert!(face.point.z.abs() < 1e-9);
        assert_eq!(class_of(trace(0.0, &behind).id), 3, "the tube's end");
        assert!(
            Scenario::parse("[sheet.surface]\nplug_proud_mm = 30.0\n", "t")
                .unwrap_err()
                .to_string()
                .contains("sheet.surface.plug_proud_mm")
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn capsule_and_plate_intersections() {
        let cap = Capsule {
            a: Point3::new(-10.0, 0.0, 0.0),
            b: Point3::new(10.0, 0.0, 0.0),
            radius_mm: 2.0,
            albedo: 0.1,
            object: 0,
        };
        let hit = cap
            .intersect(&Point3::new(0.0, 0.0, -10.0), &Vector3::z())
            .unwrap();
        assert!((hit.t - 8.0).abs() < 1e-12);
        let hit = cap
            .intersect(&Point3::new(11.0, 0.0, -10.0), &Vector3::z())
            .unwrap();
        assert!((hit.t - (10.0 - 3f64.sqrt())).abs() < 1e-9);
        assert!(cap
            .intersect(&Point3::new(13.0, 0.0, -10.0), &Vector3::z())
            .is_none());
        let plate = flat(Point2::new(0.0, 0.0), -5.0, 0.3, [4.0, 2.0], 0.5, 16);
        assert!(plate
            .intersect(&Point3::new(0.0, 0.0, -20.0), &Vector3::z(), 0)
            .is_some());
        assert!(plate
            .intersect(&Point3::new(4.5, 0.0, -20.0), &Vector3::z(), 0)
            .is_none());
    }
}
