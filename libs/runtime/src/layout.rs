//! The viewer's layout: one Rerun blueprint for every run, so `sgloc view RUN`, `sgloc run
//! --viewer` and `rerun recordings/RUN/*.rrd` open the same arranged view. The launcher writes
//! it once per run into `<run>/layout.rrd` (beside the stages' recordings, so any way of
//! opening the run's files takes it) and sends it to a live viewer.
//!
//! The views are a table ([`VIEWS`]), so what the viewer shows and what a test reads back from
//! the recording are the same list.

use rerun::blueprint::{
    Blueprint, BlueprintActivation, Horizontal, Spatial2DView, Spatial3DView, Tabs, TextLogView,
    TimeSeriesView, Vertical,
};
use std::path::{Path, PathBuf};

pub const LAYOUT_FILE: &str = "layout.rrd";

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    Image,
    Map,
    Chamber,
    Plot,
    Log,
}

impl Kind {
    /// Rerun's view class identifier.
    pub fn class(self) -> &'static str {
        match self {
            Kind::Image | Kind::Map => "2D",
            Kind::Chamber => "3D",
            Kind::Plot => "TimeSeries",
            Kind::Log => "TextLog",
        }
    }
}

pub struct ViewSpec {
    pub name: &'static str,
    pub kind: Kind,
    pub origin: &'static str,
    pub contents: &'static [&'static str],
}

/// Every view of the layout, in the order [`blueprint`] places them.
pub const VIEWS: &[ViewSpec] = &[
    // The camera's image with the markers, the search regions and the tracked markers.
    ViewSpec {
        name: "Camera",
        kind: Kind::Image,
        origin: "/camera/image",
        contents: &["$origin/**"],
    },
    // Claw errors against the truth (simulated sources), per claw.
    ViewSpec {
        name: "Claw errors",
        kind: Kind::Plot,
        origin: "/score",
        contents: &["$origin/**"],
    },
    ViewSpec {
        name: "Snap margins",
        kind: Kind::Plot,
        origin: "/snap",
        contents: &["$origin/**"],
    },
    ViewSpec {
        name: "Extrinsics",
        kind: Kind::Plot,
        origin: "/extrinsics",
        contents: &["$origin/**", "/controller/**"],
    },
    // The tube sheet as the second witness: its state (absolute, relative), the openings it
    // matched, the runner-up placement's margin, its fit and its time; the sheet's view shifted
    // against the extrinsics (a camera move it saw), and its camera against the truth.
    ViewSpec {
        name: "Sheet witness",
        kind: Kind::Plot,
        origin: "/sheet",
        contents: &[
            "$origin/**",
            "/extrinsics/sheet_shift_px",
            "/score/sheet_camera_position_error_mm",
        ],
    },
    // Each stage's latency since capture (p99), memory and threads.
    ViewSpec {
        name: "Latency and vitals",
        kind: Kind::Plot,
        origin: "/vitals",
        contents: &["$origin/**", "/detect/time_ms"],
    },
    ViewSpec {
        name: "Tube sheet (from below)",
        kind: Kind::Map,
        origin: "/map",
        contents: &["$origin/**"],
    },
    ViewSpec {
        name: "Chamber",
        kind: Kind::Chamber,
        origin: "/world",
        contents: &["$origin/**"],
    },
    // Every stage's log: reviews, corrections, warnings; the controller's gait.
    ViewSpec {
        name: "Review log",
        kind: Kind::Log,
        origin: "/",
        contents: &["/logs/**", "/robot/gait"],
    },
];

fn view(spec: &ViewSpec) -> rerun::blueprint::ContainerLike {
    let contents = spec.contents.iter().map(|c| c.to_string());
    match spec.kind {
        Kind::Image | Kind::Map => Spatial2DView::new(spec.name)
            .with_origin(spec.origin)
            .with_contents(contents)
            .into(),
        Kind::Chamber => Spatial3DView::new(spec.name)
            .with_origin(spec.origin)
            .with_contents(contents)
            .into(),
        Kind::Plot => TimeSeriesView::new(spec.name)
            .with_origin(spec.origin)
            .with_contents(contents)
            .into(),
        Kind::Log => TextLogView::new(spec.name)
            .with_origin(spec.origin)
            .with_contents(contents)
            .into(),
    }
}

/// Left: the camera over the plots; right: the map over the chamber and the review log.
pub fn blueprint() -> Blueprint {
    let by_name = |name: &str| {
        view(
            VIEWS
                .iter()
                .find(|v| v.name == name)
                .expect("a view of the table"),
        )
    };
    let plots = [
        "Claw errors",
        "Snap margins",
        "Extrinsics",
        "Sheet witness",
        "Latency and vitals",
    ];
    Blueprint::new(Horizontal::new([
        Vertical::new([by_name("Camera"), Tabs::new(plots.map(by_name)).into()]).into(),
        Vertical::new([
            by_name("Tube sheet (from below)"),
            Tabs::new([by_name("Chamber"), by_name("Review log")]).into(),
        ])
        .into(),
    ]))
    .with_auto_views(false)
}

/// Sends the layout to a recording stream (a live viewer, a file), as the default and active
/// blueprint of the application.
pub fn send(rec: &rerun::RecordingStream) -> rerun::RecordingStreamResult<()> {
    blueprint().send(
        rec,
        BlueprintActivation {
            make_active: true,
            make_default: true,
        },
    )
}

/// Writes `<run>/layout.rrd`, and sends the layout to the live viewer at `viewer` if any, for
/// the application the stages record under (`run.application_id`).
pub fn write(
    run_dir: &Path,
    application_id: &str,
    run_id: &str,
    viewer: Option<&str>,
) -> anyhow::Result<PathBuf> {
    let path = run_dir.join(LAYOUT_FILE);
    let app = || {
        rerun::ApplicationId::try_from(application_id.to_owned())
            .map_err(|e| anyhow::anyhow!("run.application_id: {e}"))
    };
    let rec = rerun::RecordingStreamBuilder::new(app()?)
        .recording_id(run_id)
        .save(&path)?;
    send(&rec)?;
    rec.flush_blocking()?;
    drop(rec);
    if let Some(url) = viewer {
        let uri = url
            .parse::<rerun::external::re_uri::ProxyUri>()
            .map_err(|e| anyhow::anyhow!("viewer {url}: {e}"))?;
        let live = rerun::RecordingStreamBuilder::new(app()?)
            .recording_id(run_id)
            .set_sinks((rerun::sink::GrpcSink::new(uri),))?;
        send(&live)?;
        live.flush_blocking()?;
    }
    Ok(path)
}
