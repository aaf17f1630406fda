//! Frame sources: a directory or glob of images, a video file, a V4L2 camera, a stream URL
//! that OpenCV's FFmpeg backend opens, or a simulated session (`sim:`, played through a
//! `Session` the simulator provides: this crate does not link it). Pure OpenCV, no IPC, so it
//! is tested on its own.

use anyhow::{anyhow, bail, Context as _, Result};
use opencv::core::{Mat, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, videoio};
use sgloc_msgs::GroundTruth;
use std::path::{Path, PathBuf};
use std::time::Duration;

mod live;
mod played;

use live::LiveSource;
use played::{DirSource, MemorySource, Played, SimSource, VideoSource};

/// A parsed `source` parameter.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceSpec {
    /// `dir:PATH` (every image in the directory, in name order) or `dir:GLOB`.
    Dir(String),
    /// `video:FILE`.
    Video(String),
    /// `camera:N` or `camera:/dev/videoN`.
    Camera(String),
    /// `rtsp://`, `rtsps://`, `http://`, `https://`: an OpenCV/FFmpeg stream.
    Url(String),
    /// `sim:SCENARIO.toml`: the simulated water chamber, rendered or read from the cache.
    Sim(String),
}

/// A simulated session a `sim:` source plays: rendered frames by index, each with the truth
/// only a scoring sink reads, on the session's own clock. The simulator implements it (the
/// `sgloc-sim-camera` stage); the plant's `sgloc-capture` has none and refuses `sim:`.
pub trait Session: Send {
    fn name(&self) -> &str;
    fn frame_count(&self) -> u32;
    /// Simulated time between two frames, ns.
    fn frame_interval_ns(&self) -> u64;
    fn frame_size_px(&self) -> (u32, u32);
    /// Frame `index` as an encoded image, its truth (`sequence` and `capture_time_ns` are set
    /// as it goes out) and whether it was rendered now (not found in the cache).
    fn frame(&mut self, index: u32) -> Result<(Vec<u8>, GroundTruth, bool)>;
    /// Renders every frame not in the cache yet; how many it rendered.
    fn render_missing(&mut self) -> Result<u32>;
}

/// Opens the session of a `sim:` scenario file.
pub type OpenSession = fn(&Path) -> Result<Box<dyn Session>>;

const IMAGE_EXTENSIONS: &[&str] = &[
    "jpg", "jpeg", "png", "bmp", "tif", "tiff", "pgm", "ppm", "webp",
];

/// A `params.source` that names no kind of source.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct NotASource(pub String);

impl std::fmt::Display for NotASource {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "`{}` is not a source: use dir:PATH, dir:GLOB, video:FILE, sim:SCENARIO.toml, camera:N, camera:/dev/videoN or an rtsp:// / http:// URL",
            self.0
        )
    }
}

impl std::error::Error for NotASource {}

impl SourceSpec {
    pub fn parse(text: &str) -> Result<Self, NotASource> {
        let text = text.trim();
        if let Some(rest) = text.strip_prefix("dir:") {
            return Ok(Self::Dir(rest.to_owned()));
        }
        if let Some(rest) = text.strip_prefix("video:") {
            return Ok(Self::Video(rest.to_owned()));
        }
        if let Some(rest) = text.strip_prefix("camera:") {
            return Ok(Self::Camera(rest.to_owned()));
        }
        if let Some(rest) = text.strip_prefix("sim:") {
            return Ok(Self::Sim(rest.to_owned()));
        }
        for scheme in ["rtsp://", "rtsps://", "http://", "https://"] {
            if text.starts_with(scheme) {
                return Ok(Self::Url(text.to_owned()));
            }
        }
        Err(NotASource(text.to_owned()))
    }

    /// Resolves relative paths against `base` (the config file's directory).
    pub fn resolved(self, base: &Path) -> Self {
        let join = |p: String| {
            if Path::new(&p).is_absolute() {
                p
            } else {
                base.join(p).to_string_lossy().into_owned()
            }
        };
        match self {
            Self::Dir(p) => Self::Dir(join(p)),
            Self::Video(p) => Self::Video(join(p)),
            Self::Sim(p) => Self::Sim(join(p)),
            other => other,
        }
    }
}

/// The image files a `dir:` source plays, in name order.
pub fn list_images(spec: &str) -> Result<Vec<PathBuf>> {
    let path = Path::new(spec);
    let mut files: Vec<PathBuf> = if path.is_dir() {
        std::fs::read_dir(path)
            .with_context(|| format!("cannot list {}", path.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
            })
            .collect()
    } else {
        glob::glob(spec)
            .map_err(|e| anyhow!("`{spec}` is neither a directory nor a valid glob: {e}"))?
            .filter_map(|p| p.ok())
            .filter(|p| p.is_file())
            .collect()
    };
    files.sort();
    if files.is_empty() {
        bail!("no image files in `{spec}`");
    }
    Ok(files)
}

/// What reading the next frame gave.
pub enum Next {
    Frame(Mat),
    /// A frame could not be had this time (unreadable file, dropped stream); the source goes on.
    Failed(anyhow::Error),
    /// Waiting before the next reconnection attempt.
    Waiting,
    Exhausted,
}

/// A source: one of the finite ones, or a camera or stream.
enum SourceKind {
    Dir(DirSource),
    Video(VideoSource),
    Sim(SimSource),
    Memory(MemorySource),
    Live(LiveSource),
}

impl SourceKind {
    /// The source as one with an end (`None`: a camera or stream).
    fn played(&self) -> Option<&dyn Played> {
        match self {
            Self::Dir(s) => Some(s),
            Self::Video(s) => Some(s),
            Self::Sim(s) => Some(s),
            Self::Memory(s) => Some(s),
            Self::Live(_) => None,
        }
    }

    fn played_mut(&mut self) -> Option<&mut dyn Played> {
        match self {
            Self::Dir(s) => Some(s),
            Self::Video(s) => Some(s),
            Self::Sim(s) => Some(s),
            Self::Memory(s) => Some(s),
            Self::Live(_) => None,
        }
    }
}

pub struct FrameSource {
    kind: SourceKind,
    /// Whole plays of a finite source still to go after this one.
    plays_left: u32,
    colour: bool,
    /// Frames taken from a finite source so far, over all plays (failed ones included): the
    /// next frame's place in the play order.
    position: u64,
    /// The simulator's truth of the frame `next_frame` returned last (`sim:` only).
    pub last_truth: Option<GroundTruth>,
    /// The stream's own time of the live frame `next_frame` returned last, ms (OpenCV's
    /// position: an RTP stream's presentation time, a V4L2 buffer's timestamp).
    pub last_stream_ms: Option<f64>,
    /// Whether that frame was the first after the stream was (re)opened.
    pub first_after_open: bool,
}

/// Why a `sim:` source does not open in the plant's capture.
pub const NO_SIMULATOR: &str =
    "`sim:` sources are the simulator's: the plant's sgloc-capture has no simulator in it; run this stage as `exe = \"sgloc-sim-camera\"`";

const STREAM_OPEN_TIMEOUT_MS: i32 = 10_000;
const STREAM_READ_TIMEOUT_MS: i32 = 3_000;

fn open_capture(spec: &SourceSpec) -> Result<videoio::VideoCapture> {
    let capture = match spec {
        SourceSpec::Video(path) => videoio::VideoCapture::from_file(path, videoio::CAP_ANY)?,
        SourceSpec::Url(url) => {
            // A stream that stops (a camera reboot) fails the read within seconds, so the
            // source reconnects, instead of FFmpeg's 30 s.
            let params = Vector::<i32>::from_slice(&[
                videoio::CAP_PROP_OPEN_TIMEOUT_MSEC,
                STREAM_OPEN_TIMEOUT_MS,
                videoio::CAP_PROP_READ_TIMEOUT_MSEC,
                STREAM_READ_TIMEOUT_MS,
            ]);
            videoio::VideoCapture::from_file_with_params(url, videoio::CAP_FFMPEG, &params)?
        }
        SourceSpec::Camera(dev) => match dev.parse::<i32>() {
            Ok(index) => videoio::VideoCapture::new(index, videoio::CAP_V4L2)?,
            Err(_) => videoio::VideoCapture::from_file(dev, videoio::CAP_V4L2)?,
        },
        SourceSpec::Dir(_) | SourceSpec::Sim(_) => unreachable!("not opened with VideoCapture"),
    };
    if !capture.is_opened()? {
        bail!("OpenCV cannot open {spec:?}");
    }
    Ok(capture)
}

impl FrameSource {
    /// `repeat`: how many times a finite source (dir, video) is played; live sources never end.
    /// `retry`: the longest delay between attempts to reopen a live source.
    /// `sessions` opens a `sim:` source's scenario (none in a plant build).
    pub fn open(
        spec: &SourceSpec,
        colour: bool,
        repeat: u32,
        retry: Duration,
        sessions: Option<OpenSession>,
    ) -> Result<Self> {
        let kind = match spec {
            SourceSpec::Dir(d) => SourceKind::Dir(DirSource::new(list_images(d)?)),
            SourceSpec::Video(path) => SourceKind::Video(VideoSource::open(path)?),
            SourceSpec::Sim(scenario) => {
                let Some(open) = sessions else {
                    bail!("{}", NO_SIMULATOR)
                };
                SourceKind::Sim(SimSource::new(open(Path::new(scenario))?))
            }
            SourceSpec::Camera(_) | SourceSpec::Url(_) => {
                SourceKind::Live(LiveSource::new(spec, retry))
            }
        };
        Ok(Self {
            kind,
            plays_left: repeat.max(1) - 1,
            colour,
            position: 0,
            last_truth: None,
            last_stream_ms: None,
            first_after_open: false,
        })
    }

    /// Decodes one play of a finite source into memory, so frames go out at rates decoding
    /// could not keep up with (benchmarks, soaks). A frame that fails to decode is skipped;
    /// more than `max_bytes` of pixels is refused.
    pub fn preload(&mut self, max_bytes: usize) -> Result<()> {
        if self.is_live() {
            bail!("field `preload`: a live source cannot be preloaded");
        }
        let Some(length) = self.play_length() else {
            bail!("field `preload`: the source does not say how many frames it has");
        };
        let (plays_left, name) = (self.plays_left, self.describe_next());
        self.plays_left = 0;
        let mut frames = Vec::new();
        let mut bytes = 0usize;
        for _ in 0..length {
            let what = self.describe_next();
            match self.read_next() {
                Next::Frame(mat) => {
                    bytes += mat.total() * mat.elem_size()?;
                    if bytes > max_bytes {
                        bail!(
                            "field `preload`: one play of {name} is over {} MB of pixels",
                            max_bytes >> 20
                        );
                    }
                    frames.push((mat, self.last_truth.take()));
                }
                Next::Exhausted | Next::Waiting => break,
                Next::Failed(e) => eprintln!("sgloc-capture: preload skips {what}: {e:#}"),
            }
        }
        if frames.is_empty() {
            bail!("field `preload`: {name} gave no frame");
        }
        self.kind = SourceKind::Memory(MemorySource::new(name, frames));
        self.plays_left = plays_left;
        self.position = 0;
        Ok(())
    }

    /// Bytes of one frame, where the source says before its first frame.
    pub fn frame_bytes_hint(&self) -> Option<usize> {
        let bpp = if self.colour { 3 } else { 1 };
        self.kind.played()?.frame_bytes_hint(bpp)
    }

    /// Frames in one play of a finite source (`None` for a live one, or a video that does not
    /// say).
    pub fn play_length(&self) -> Option<u64> {
        self.kind.played()?.play_length()
    }

    /// A `sim:` source's simulated time between frames, ns.
    pub fn sim_frame_interval_ns(&self) -> Option<u64> {
        match &self.kind {
            SourceKind::Sim(sim) => Some(sim.frame_interval_ns()),
            _ => None,
        }
    }

    /// Renders every frame of a `sim:` source not in the cache yet; how many it rendered.
    pub fn render_all(&mut self) -> Result<u32> {
        match &mut self.kind {
            SourceKind::Sim(sim) => sim.render_all(),
            _ => Ok(0),
        }
    }

    /// What a live source reads (None for the others).
    pub fn spec(&self) -> Option<&SourceSpec> {
        match &self.kind {
            SourceKind::Live(live) => Some(&live.spec),
            _ => None,
        }
    }

    /// Whether the source is a camera or stream (it cannot be rewound or resumed).
    pub fn is_live(&self) -> bool {
        matches!(self.kind, SourceKind::Live(_))
    }

    /// The next frame's place in the play order (plays times play length plus index).
    pub fn position(&self) -> u64 {
        self.position
    }

    /// Frames this source rendered itself (a `sim:` source without a cached render).
    pub fn rendered(&self) -> u32 {
        match &self.kind {
            SourceKind::Sim(sim) => sim.rendered(),
            _ => 0,
        }
    }

    /// Moves a finite source to `position` in its play order, so a restarted capture goes on
    /// after the last frame it published. Returns false when that is past the end.
    pub fn seek(&mut self, position: u64) -> Result<bool> {
        let Some(length) = self.play_length() else {
            return Ok(true);
        };
        let plays_total = self.plays_left as u64 + 1;
        let past_end = position >= length * plays_total;
        let index = if past_end {
            self.plays_left = 0;
            None
        } else {
            self.plays_left -= (position / length) as u32;
            Some(position % length)
        };
        if let Some(played) = self.kind.played_mut() {
            played.seek(index)?;
        }
        self.position = position;
        Ok(!past_end)
    }

    fn imread_flags(&self) -> i32 {
        if self.colour {
            imgcodecs::IMREAD_COLOR
        } else {
            imgcodecs::IMREAD_GRAYSCALE
        }
    }

    /// A short description of where the current frame came from, for error messages.
    pub fn describe_next(&self) -> String {
        match &self.kind {
            SourceKind::Live(live) => format!("{:?}", live.spec),
            kind => kind.played().map(|p| p.describe_next()).unwrap_or_default(),
        }
    }

    pub fn next_frame(&mut self) -> Next {
        let before = self.position;
        let next = self.read_next();
        if !self.is_live() && !matches!(next, Next::Exhausted | Next::Waiting) {
            self.position = before + 1;
        }
        next
    }

    fn read_next(&mut self) -> Next {
        let flags = self.imread_flags();
        self.last_truth = None;
        if let SourceKind::Live(live) = &mut self.kind {
            let (next, stream_ms, first_after_open) = live.read();
            self.last_stream_ms = stream_ms;
            self.first_after_open = first_after_open;
            return next;
        }
        let played = self.kind.played_mut().expect("not live");
        // The end of a play: the next play from its first frame, while plays are left.
        let read = match played.read(flags) {
            None if self.plays_left > 0 => {
                self.plays_left -= 1;
                if let Err(e) = played.rewind() {
                    return Next::Failed(e);
                }
                played.read(flags)
            }
            read => read,
        };
        match read {
            Some(Ok((mat, truth))) => {
                self.last_truth = truth;
                Next::Frame(mat)
            }
            Some(Err(e)) => Next::Failed(e),
            None => Next::Exhausted,
        }
    }
}

/// Reads an image file; errors name the file.
pub fn read_image(path: &Path, flags: i32) -> Result<Mat> {
    let bytes =
        std::fs::read(path).with_context(|| format!("cannot read image {}", path.display()))?;
    let mat = imgcodecs::imdecode(&Vector::<u8>::from_slice(&bytes), flags)
        .with_context(|| format!("cannot decode image {}", path.display()))?;
    if mat.empty() {
        bail!("{} is not a readable image", path.display());
    }
    Ok(mat)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    #[test]
    fn parses_sources() {
        assert_eq!(
            SourceSpec::parse("dir:a/b"),
            Ok(SourceSpec::Dir("a/b".into()))
        );
        assert_eq!(
            SourceSpec::parse("camera:0"),
            Ok(SourceSpec::Camera("0".into()))
        );
        assert_eq!(
            SourceSpec::parse("rtsp://10.0.0.5/stream1"),
            Ok(SourceSpec::Url("rtsp://10.0.0.5/stream1".into()))
        );
        assert!(SourceSpec::parse("ftp://x").is_err());
        assert_eq!(
            SourceSpec::Dir("imgs".into()).resolved(Path::new("/conf")),
            SourceSpec::Dir("/conf/imgs".into())
        );
    }

    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("sgloc-capture-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn write_png(path: &Path, value: u8) {
        let mat = Mat::new_rows_cols_with_default(
            4,
            6,
            opencv::core::CV_8UC1,
            opencv::core::Scalar::all(f64::from(value)),
        )
        .unwrap();
        imgcodecs::imwrite(path.to_str().unwrap(), &mat, &Vector::new()).unwrap();
    }

    #[test]
    fn directory_plays_in_name_order_and_repeats() {
        let dir = temp_dir("order");
        write_png(&dir.join("b.png"), 20);
        write_png(&dir.join("a.png"), 10);
        std::fs::write(dir.join("notes.txt"), "not an image").unwrap();
        let spec = SourceSpec::Dir(dir.to_string_lossy().into());
        let mut source = FrameSource::open(&spec, false, 2, Duration::from_secs(1), None).unwrap();
        let mut values = Vec::new();
        loop {
            match source.next_frame() {
                Next::Frame(m) => values.push(*m.at_2d::<u8>(0, 0).unwrap()),
                Next::Exhausted => break,
                _ => panic!("unexpected"),
            }
        }
        assert_eq!(values, vec![10, 20, 10, 20]);
    }

    #[test]
    fn unreadable_file_fails_alone() {
        let dir = temp_dir("bad");
        write_png(&dir.join("a.png"), 10);
        std::fs::write(dir.join("b.png"), "garbage").unwrap();
        write_png(&dir.join("c.png"), 30);
        let spec = SourceSpec::Dir(dir.to_string_lossy().into());
        let mut source = FrameSource::open(&spec, true, 1, Duration::from_secs(1), None).unwrap();
        assert!(matches!(source.next_frame(), Next::Frame(m) if m.channels() == 3));
        match source.next_frame() {
            Next::Failed(e) => assert!(e.to_string().contains("b.png"), "{e}"),
            _ => panic!("b.png must fail"),
        }
        assert!(matches!(source.next_frame(), Next::Frame(_)));
        assert!(matches!(source.next_frame(), Next::Exhausted));
    }

    #[test]
    fn empty_directory_is_an_error() {
        let dir = temp_dir("empty");
        assert!(list_images(dir.to_str().unwrap()).is_err());
    }

    #[test]
    fn video_file_plays_every_frame_and_repeats() {
        let dir = temp_dir("video");
        let path = dir.join("clip.avi");
        write_clip(&path);
        let spec = SourceSpec::Video(path.to_string_lossy().into());
        let mut source = FrameSource::open(&spec, true, 2, Duration::from_secs(1), None).unwrap();
        let mut levels = Vec::new();
        loop {
            match source.next_frame() {
                Next::Frame(m) => {
                    assert_eq!((m.cols(), m.rows()), (64, 48));
                    levels.push(m.at_2d::<opencv::core::Vec3b>(10, 10).unwrap()[0]);
                }
                Next::Exhausted => break,
                Next::Failed(e) => panic!("{e:#}"),
                Next::Waiting => panic!("a file never waits"),
            }
        }
        assert_eq!(levels.len(), 10, "two plays of five frames");
        // MJPG is lossy: the levels come back close, in order, twice.
        for (i, level) in levels.iter().enumerate() {
            assert!(
                (*level as i32 - 40 * (i as i32 % 5)).abs() <= 3,
                "frame {i}: {level}"
            );
        }
    }

    /// Writes a 5-frame MJPG AVI whose frames have grey levels 0, 40, 80, 120, 160.
    fn write_clip(path: &Path) {
        let fourcc = videoio::VideoWriter::fourcc('M', 'J', 'P', 'G').unwrap();
        let mut writer = videoio::VideoWriter::new(
            path.to_str().unwrap(),
            fourcc,
            10.0,
            opencv::core::Size::new(64, 48),
            true,
        )
        .unwrap();
        assert!(
            writer.is_opened().unwrap(),
            "OpenCV cannot write MJPG AVI here"
        );
        for i in 0..5 {
            let frame = Mat::new_rows_cols_with_default(
                48,
                64,
                opencv::core::CV_8UC3,
                opencv::core::Scalar::all(40.0 * i as f64),
            )
            .unwrap();
            writer.write(&frame).unwrap();
        }
        writer.release().unwrap();
    }

    /// A stream source over HTTP from a server on loopback: frames arrive, and when the stream
    /// ends the source reports it lost and retries instead of ending (a camera does not end).
    #[test]
    fn http_stream_is_read_and_retried_when_it_ends() {
        use std::io::{Read, Write};
        let dir = temp_dir("http");
        let clip = dir.join("clip.avi");
        write_clip(&clip);
        let body = std::fs::read(&clip).unwrap();
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        std::thread::spawn(move || {
            for stream in listener.incoming().take(8) {
                let Ok(mut stream) = stream else { continue };
                let mut request = [0u8; 4096];
                let _ = stream.read(&mut request);
                let head = format!("HTTP/1.1 200 OK\r\nContent-Type: video/x-msvideo\r\nContent-Length: {}\r\nConnection: close\r\n\r\n", body.len());
                let _ = stream.write_all(head.as_bytes());
                let _ = stream.write_all(&body);
            }
        });
        let spec = SourceSpec::parse(&format!("http://127.0.0.1:{port}/clip.avi")).unwrap();
        let mut source =
            FrameSource::open(&spec, false, 1, Duration::from_millis(10), None).unwrap();
        let mut frames = 0;
        let mut lost = false;
        let started = Instant::now();
        while started.elapsed() < Duration::from_secs(60) {
            match source.next_frame() {
                Next::Frame(m) => {
                    assert_eq!((m.cols(), m.rows()), (64, 48));
                    frames += 1;
                }
                Next::Failed(e) if frames > 0 => {
                    assert!(e.to_string().contains("will retry"), "{e:#}");
                    lost = true;
                    break;
                }
                Next::Failed(e) => panic!("stream did not open: {e:#}"),
                Next::Waiting => std::thread::sleep(Duration::from_millis(5)),
                Next::Exhausted => panic!("a stream never ends"),
            }
        }
        assert_eq!(frames, 5);
        assert!(lost);
        assert!(matches!(
            source.next_frame(),
            Next::Waiting | Next::Frame(_) | Next::Failed(_)
        ));
    }

    #[test]
    fn missing_video_is_an_error_naming_it() {
        let e = FrameSource::open(
            &SourceSpec::Video("/nonexistent/clip.avi".into()),
            false,
            1,
            Duration::from_secs(1),
            None,
        )
        .err()
        .unwrap();
        assert!(e.to_string().contains("/nonexistent/clip.avi"), "{e}");
    }

    #[test]
    fn missing_camera_is_retried_not_fatal() {
        let spec = SourceSpec::Camera("/dev/video-does-not-exist".into());
        let mut source = FrameSource::open(&spec, false, 1, Duration::from_secs(60), None).unwrap();
        assert!(matches!(until_not_waiting(&mut source), Next::Failed(_)));
        assert!(matches!(source.next_frame(), Next::Waiting));
    }

    /// The source's next answer other than `Waiting` (a hang guard, not a time bound).
    fn until_not_waiting(source: &mut FrameSource) -> Next {
        let started = Instant::now();
        loop {
            match source.next_frame() {
                Next::Waiting if started.elapsed() < Duration::from_secs(60) => {
                    std::thread::sleep(Duration::from_millis(5))
                }
                next => return next,
            }
        }
    }

    /// A stream whose server takes the connection and never answers (a camera half up):
    /// opening it does not hold the stage, which goes on answering `Waiting` and so still
    /// sees a stop signal.
    #[test]
    fn a_stream_that_never_answers_does_not_hold_the_stage() {
        let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let port = listener.local_addr().unwrap().port();
        let (accepted_tx, accepted) = std::sync::mpsc::channel();
        let (release_tx, release) = std::sync::mpsc::channel::<()>();
        std::thread::spawn(move || {
            let (held, _) = listener.accept().unwrap();
            accepted_tx.send(()).unwrap();
            let _ = release.recv();
            drop(held);
        });
        let spec = SourceSpec::parse(&format!("rtsp://127.0.0.1:{port}/never")).unwrap();
        let mut source =
            FrameSource::open(&spec, false, 1, Duration::from_millis(100), None).unwrap();
        assert!(
            matches!(source.next_frame(), Next::Waiting),
            "the attempt starts on its own thread"
        );
        accepted
            .recv_timeout(Duration::from_secs(60))
            .expect("the source connects");
        for _ in 0..3 {
            assert!(
                matches!(source.next_frame(), Next::Waiting),
                "the server has not answered: nothing to give yet"
            );
        }
        // The server goes away: the attempt fails and is retried.
        release_tx.send(()).unwrap();
        match until_not_waiting(&mut source) {
            Next::Failed(e) => assert!(format!("{e:#}").contains("will retry in 100ms"), "{e:#}"),
            _ => panic!("a server that hangs up is no stream"),
        }
    }

    /// Attempts on a camera that is not there start 100 ms apart and back off to the
    /// configured delay, so one that comes up is read soon without a busy loop on one that
    /// stays down.
    #[test]
    fn reconnection_attempts_back_off_to_the_configured_delay() {
        let spec = SourceSpec::Camera("/dev/video-does-not-exist".into());
        let mut source =
            FrameSource::open(&spec, false, 1, Duration::from_millis(300), None).unwrap();
        let mut delays = Vec::new();
        while delays.len() < 4 {
            match until_not_waiting(&mut source) {
                Next::Failed(e) => delays.push(
                    format!("{e:#}")
                        .split("will retry in ")
                        .nth(1)
                        .map(|d| d.split(':').next().unwrap().to_owned()),
                ),
                _ => panic!("no such camera"),
            }
        }
        let delays: Vec<_> = delays.into_iter().map(Option::unwrap).collect();
        assert_eq!(delays, ["100ms", "200ms", "300ms", "300ms"]);
    }
}
