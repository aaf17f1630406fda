//! A borrowed 8-bit grey image with bilinear sampling: what the edge fit and the pattern
//! reading sample.

use anyhow::{anyhow, Result};
use opencv::core::Mat;
use opencv::prelude::*;

/// A borrowed 8-bit grey image with bilinear sampling.
pub struct GreyView<'a> {
    pixels: &'a [u8],
    width: usize,
    height: usize,
    stride: usize,
}

impl<'a> GreyView<'a> {
    pub fn new(mat: &'a Mat) -> Result<Self> {
        if mat.typ() != opencv::core::CV_8UC1 {
            return Err(anyhow!("edge refinement needs an 8-bit grey image"));
        }
        let stride = mat.step1(0)?;
        let height = mat.rows() as usize;
        let width = mat.cols() as usize;
        // Safety: a continuous or strided 8-bit Mat of `rows` rows of `step` bytes.
        let pixels = unsafe {
            std::slice::from_raw_parts(mat.data(), stride * (height.saturating_sub(1)) + width)
        };
        Ok(Self {
            pixels,
            width,
            height,
            stride,
        })
    }

    pub fn from_slice(pixels: &'a [u8], width: usize, height: usize) -> Self {
        Self {
            pixels,
            width,
            height,
            stride: width,
        }
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// The grey level of pixel (x, y) (which must be inside).
    #[inline(always)]
    pub fn pixel(&self, x: usize, y: usize) -> f64 {
        f64::from(self.pixels[y * self.stride + x])
    }

    /// Bilinear intensity at (x, y) (pixel centres at integers); `None` outside.
    #[inline]
    pub(crate) fn at(&self, x: f64, y: f64) -> Option<f64> {
        self.contains(x, y).then(|| self.at_inside(x, y))
    }

    #[inline(always)]
    pub(crate) fn contains(&self, x: f64, y: f64) -> bool {
        x >= 0.0 && y >= 0.0 && x <= (self.width - 1) as f64 && y <= (self.height - 1) as f64
    }

    /// `at` for a point known to be inside (`contains`): the edge profiles' inner loop.
    #[inline(always)]
    pub(crate) fn at_inside(&self, x: f64, y: f64) -> f64 {
        // Truncation is the floor here (both are >= 0), and far cheaper: without SSE4.1 in the
        // baseline x86-64 target, `floor` is a libm call, two per sample of every edge profile.
        let (x0, y0) = (x as usize, y as usize);
        let (fx, fy) = (x - x0 as f64, y - y0 as f64);
        let row0 = y0 * self.stride;
        // On the last row or column the weight of the one beyond is 0: read the edge pixel again.
        let dx = usize::from(x0 + 1 < self.width);
        let row1 = if y0 + 1 < self.height {
            row0 + self.stride
        } else {
            row0
        };
        let p = |i: usize| f64::from(self.pixels[i]);
        let top = p(row0 + x0) + (p(row0 + x0 + dx) - p(row0 + x0)) * fx;
        let bottom = p(row1 + x0) + (p(row1 + x0 + dx) - p(row1 + x0)) * fx;
        top + (bottom - top) * fy
    }
}
