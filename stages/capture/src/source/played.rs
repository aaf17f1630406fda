//! The finite sources, each played from its first frame to its last: a directory of images, a
//! video file, a simulated session, one play decoded into memory. Where a play ends and the
//! next begins is the `FrameSource`'s, once for all of them.

use super::{open_capture, read_image, Session, SourceSpec};
use anyhow::{anyhow, bail, Result};
use opencv::core::{Mat, Vector};
use opencv::prelude::*;
use opencv::{imgcodecs, videoio};
use sgloc_msgs::GroundTruth;
use std::path::{Path, PathBuf};

/// A frame of a play and, for a simulated one, its truth.
pub(super) type PlayedFrame = (Mat, Option<GroundTruth>);

/// A source with an end.
pub(super) trait Played {
    /// Frames in one play (`None`: a video that does not say).
    fn play_length(&self) -> Option<u64>;
    /// Bytes of one frame of `bpp` bytes a pixel, where the source says before its first frame.
    fn frame_bytes_hint(&self, bpp: usize) -> Option<usize>;
    /// Where the next frame comes from, for error messages.
    fn describe_next(&self) -> String;
    /// The play's next frame; `None` at the play's end.
    fn read(&mut self, imread_flags: i32) -> Option<Result<PlayedFrame>>;
    /// To frame `index` of the play, or past its last frame (`None`).
    fn seek(&mut self, index: Option<u64>) -> Result<()>;
    /// Back to the first frame, for the next play.
    fn rewind(&mut self) -> Result<()> {
        self.seek(Some(0))
    }
}

/// The next index of a play of `len` frames indexed from `next`; `None` at its end.
fn next_index(next: &mut usize, len: usize) -> Option<usize> {
    (*next < len).then(|| {
        *next += 1;
        *next - 1
    })
}

/// `seek` for a source read by index.
fn seek_index(next: &mut usize, len: usize, index: Option<u64>) {
    *next = index.map_or(len, |i| (i as usize).min(len));
}

/// `dir:`: image files in name order.
pub(super) struct DirSource {
    files: Vec<PathBuf>,
    next: usize,
}

impl DirSource {
    pub(super) fn new(files: Vec<PathBuf>) -> Self {
        Self { files, next: 0 }
    }
}

impl Played for DirSource {
    fn play_length(&self) -> Option<u64> {
        Some(self.files.len() as u64)
    }
    fn frame_bytes_hint(&self, _bpp: usize) -> Option<usize> {
        None
    }
    fn describe_next(&self) -> String {
        self.files
            .get(self.next)
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| "end of directory".into())
    }
    fn read(&mut self, imread_flags: i32) -> Option<Result<PlayedFrame>> {
        let index = next_index(&mut self.next, self.files.len())?;
        Some(read_image(&self.files[index], imread_flags).map(|mat| (mat, None)))
    }
    fn seek(&mut self, index: Option<u64>) -> Result<()> {
        seek_index(&mut self.next, self.files.len(), index);
        Ok(())
    }
}

/// `video:`: a file OpenCV decodes, read in order.
pub(super) struct VideoSource {
    path: String,
    capture: videoio::VideoCapture,
    /// Frames the file says it has (0: it does not say).
    length: u64,
}

impl VideoSource {
    pub(super) fn open(path: &str) -> Result<Self> {
        if !Path::new(path).is_file() {
            bail!("video file {path} does not exist");
        }
        let capture = open_capture(&SourceSpec::Video(path.to_owned()))?;
        let length = capture
            .get(videoio::CAP_PROP_FRAME_COUNT)
            .unwrap_or(0.0)
            .max(0.0) as u64;
        Ok(Self {
            path: path.to_owned(),
            capture,
            length,
        })
    }
}

impl Played for VideoSource {
    fn play_length(&self) -> Option<u64> {
        (self.length > 0).then_some(self.length)
    }
    fn frame_bytes_hint(&self, bpp: usize) -> Option<usize> {
        let w = self
            .capture
            .get(videoio::CAP_PROP_FRAME_WIDTH)
            .unwrap_or(0.0);
        let h = self
            .capture
            .get(videoio::CAP_PROP_FRAME_HEIGHT)
            .unwrap_or(0.0);
        (w > 0.0 && h > 0.0).then_some(w as usize * h as usize * bpp)
    }
    fn describe_next(&self) -> String {
        self.path.clone()
    }
    fn read(&mut self, _imread_flags: i32) -> Option<Result<PlayedFrame>> {
        let mut mat = Mat::default();
        match self.capture.read(&mut mat) {
            Ok(true) if !mat.empty() => Some(Ok((mat, None))),
            Ok(_) => None,
            Err(e) => Some(Err(anyhow!("reading {}: {e}", self.path))),
        }
    }
    fn rewind(&mut self) -> Result<()> {
        self.capture
            .set(videoio::CAP_PROP_POS_FRAMES, 0.0)
            .map(|_| ())
            .map_err(|e| anyhow!("cannot rewind {}: {e}", self.path))
    }
    fn seek(&mut self, index: Option<u64>) -> Result<()> {
        let to = index.unwrap_or(self.length);
        if !self.capture.set(videoio::CAP_PROP_POS_FRAMES, to as f64)? && index.is_some() {
            bail!("cannot seek {} to frame {to}", self.path);
        }
        Ok(())
    }
}

/// `sim:`: a simulated session, rendered or read from the render cache.
pub(super) struct SimSource {
    session: Box<dyn Session>,
    next: usize,
    /// Frames rendered here (not found in the cache).
    rendered: u32,
}

impl SimSource {
    pub(super) fn new(session: Box<dyn Session>) -> Self {
        Self {
            session,
            next: 0,
            rendered: 0,
        }
    }

    pub(super) fn frame_interval_ns(&self) -> u64 {
        self.session.frame_interval_ns()
    }

    pub(super) fn rendered(&self) -> u32 {
        self.rendered
    }

    /// Renders every frame not in the cache yet; how many it rendered.
    pub(super) fn render_all(&mut self) -> Result<u32> {
        let count = self.session.render_missing()?;
        self.rendered += count;
        Ok(count)
    }
}

impl Played for SimSource {
    fn play_length(&self) -> Option<u64> {
        Some(self.session.frame_count() as u64)
    }
    fn frame_bytes_hint(&self, bpp: usize) -> Option<usize> {
        let (w, h) = self.session.frame_size_px();
        Some(w as usize * h as usize * bpp)
    }
    fn describe_next(&self) -> String {
        format!("{} frame {}", self.session.name(), self.next)
    }
    fn read(&mut self, imread_flags: i32) -> Option<Result<PlayedFrame>> {
        let index = next_index(&mut self.next, self.session.frame_count() as usize)? as u32;
        Some(match self.session.frame(index) {
            Ok((encoded, truth, fresh)) => {
                self.rendered += u32::from(fresh);
                match imgcodecs::imdecode(&Vector::<u8>::from_slice(&encoded), imread_flags) {
                    Ok(mat) if !mat.empty() => Ok((mat, Some(truth))),
                    Ok(_) => Err(anyhow!("simulated frame {index} does not decode")),
                    Err(e) => Err(anyhow!("simulated frame {index}: {e}")),
                }
            }
            Err(e) => Err(e.context(format!("simulated frame {index}"))),
        })
    }
    fn seek(&mut self, index: Option<u64>) -> Result<()> {
        seek_index(&mut self.next, self.session.frame_count() as usize, index);
        Ok(())
    }
}

/// One play of another source, decoded into memory (`preload`).
pub(super) struct MemorySource {
    name: String,
    frames: Vec<PlayedFrame>,
    next: usize,
}

impl MemorySource {
    pub(super) fn new(name: String, frames: Vec<PlayedFrame>) -> Self {
        Self {
            name,
            frames,
            next: 0,
        }
    }
}

impl Played for MemorySource {
    fn play_length(&self) -> Option<u64> {
        Some(self.frames.len() as u64)
    }
    fn frame_bytes_hint(&self, bpp: usize) -> Option<usize> {
        self.frames
            .iter()
            .map(|(m, _)| m.cols() as usize * m.rows() as usize * bpp)
            .max()
    }
    fn describe_next(&self) -> String {
        format!("{} (preloaded) frame {}", self.name, self.next)
    }
    fn read(&mut self, _imread_flags: i32) -> Option<Result<PlayedFrame>> {
        let index = next_index(&mut self.next, self.frames.len())?;
        let (mat, truth) = &self.frames[index];
        // A header over the stored pixels, not a copy (`Mat::clone` copies): the capture
        // copies them once, into the shared-memory loan.
        // Safety: the stored frames are never changed or dropped while the source lives, and
        // the capture drops each frame before asking for the next.
        let header = unsafe {
            Mat::new_rows_cols_with_data_unsafe(
                mat.rows(),
                mat.cols(),
                mat.typ(),
                mat.data() as *mut std::ffi::c_void,
                opencv::core::Mat_AUTO_STEP,
            )
        };
        Some(
            header
                .map(|m| (m, *truth))
                .map_err(|e| anyhow!("preloaded frame: {e}")),
        )
    }
    fn seek(&mut self, index: Option<u64>) -> Result<()> {
        seek_index(&mut self.next, self.frames.len(), index);
        Ok(())
    }
}
