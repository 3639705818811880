//! Lucas-Kanade refinement of KLT tracks against their anchor patches (the `klt` front end's
//! `anchor_warp="affine"`): chained frame-to-frame tracking drifts, so each track is
//! re-registered against the keyframe image where it was detected.
//!
//! For each track the anchor patch is resampled through the inverse of the local affine
//! motion around the track (`ainv`, fitted from the track's neighbours), so that it has the
//! current frame's geometry; then translational Lucas-Kanade (template gradients, Scharr,
//! fixed Hessian; OpenCV's `calcOpticalFlowPyrLK` iteration on one level) refines the
//! position from the chained estimate, with both windows normalised to a common mean and
//! contrast (an exposure change breaks brightness constancy): the current window at every
//! iteration, over exactly the pixels compared. Everything is in `f32`: no 8-bit
//! quantisation of the warped template.

use crate::error::{Error, Result};
use crate::simd::with_avx2_twin;
use rayon::prelude::*;

/// A borrowed 8-bit grey image, row-major.
#[derive(Clone, Copy, Debug)]
pub struct GrayImage<'a> {
    data: &'a [u8],
    width: usize,
    height: usize,
}

impl<'a> GrayImage<'a> {
    pub fn new(data: &'a [u8], width: usize, height: usize, name: &str) -> Result<Self> {
        if width < 2 || height < 2 {
            return Err(Error::invalid(name, format!("an image of at least 2 x 2 pixels, got {height} x {width}")));
        }
        if data.len() != width * height {
            return Err(Error::invalid(name, format!("{} bytes for {height} x {width}, got {}", width * height, data.len())));
        }
        Ok(GrayImage { data, width, height })
    }

    #[inline]
    fn at(&self, x: isize, y: isize) -> f32 {
        // Replicated border, as OpenCV's BORDER_REPLICATE.
        let xi = x.clamp(0, self.width as isize - 1) as usize;
        let yi = y.clamp(0, self.height as isize - 1) as usize;
        self.data[yi * self.width + xi] as f32
    }

    /// [`Self::bilinear`] where the caller knows that `(x, y)` and `(x + 1, y + 1)` are
    /// inside the image (no border clamping; the same arithmetic, so the same value).
    #[inline]
    fn bilinear_inside(&self, x: f32, y: f32) -> f32 {
        // x, y >= 0: truncation is the floor (and no libm call on baseline x86-64).
        let (x0, y0) = ((x as u32) as f32, (y as u32) as f32);
        let (fx, fy) = (x - x0, y - y0);
        let i = y0 as usize * self.width + x0 as usize;
        let d = self.data;
        let top = d[i] as f32 * (1.0 - fx) + d[i + 1] as f32 * fx;
        let bottom = d[i + self.width] as f32 * (1.0 - fx) + d[i + self.width + 1] as f32 * fx;
        top * (1.0 - fy) + bottom * fy
    }

    #[inline]
    fn bilinear(&self, x: f32, y: f32) -> f32 {
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (xi, yi) = (x0 as isize, y0 as isize);
        let top = self.at(xi, yi) * (1.0 - fx) + self.at(xi + 1, yi) * fx;
        let bottom = self.at(xi, yi + 1) * (1.0 - fx) + self.at(xi + 1, yi + 1) * fx;
        top * (1.0 - fy) + bottom * fy
    }
}

/// Parameters of [`refine_affine`].
#[derive(Clone, Copy, Debug)]
pub struct RefineParams {
    /// Side of the Lucas-Kanade window (odd, >= 3).
    pub win: usize,
    /// Search range around the chained estimate (pixels, >= 2): a track whose estimate
    /// moves further (in x or y) fails.
    pub margin: usize,
    /// Iteration limit and the step (pixels) below which the iteration stops.
    pub max_iter: usize,
    pub eps: f32,
    /// Smallest eigenvalue of the window's gradient matrix per pixel, in (grey levels /
    /// pixel)² of the normalised template, below which the track fails (a flat patch).
    pub min_eig: f32,
}

impl Default for RefineParams {
    fn default() -> Self {
        RefineParams { win: 21, margin: 6, max_iter: 30, eps: 0.01, min_eig: 0.01 }
    }
}

impl RefineParams {
    fn validate(&self) -> Result<()> {
        if self.win < 3 || self.win.is_multiple_of(2) {
            return Err(Error::invalid("win", format!("an odd integer >= 3, got {}", self.win)));
        }
        if self.margin < 2 {
            return Err(Error::invalid("margin", format!("an integer >= 2, got {}", self.margin)));
        }
        if self.max_iter == 0 {
            return Err(Error::invalid("max_iter", "an integer >= 1, got 0"));
        }
        if !(self.eps.is_finite() && self.eps > 0.0) {
            return Err(Error::invalid("eps", format!("a finite number > 0, got {}", self.eps)));
        }
        if !(self.min_eig.is_finite() && self.min_eig >= 0.0) {
            return Err(Error::invalid("min_eig", format!("a finite number >= 0, got {}", self.min_eig)));
        }
        Ok(())
    }
}

const NORM_MEAN: f32 = 128.0;
const NORM_STD: f32 = 40.0;

/// The template window and its normalised gradients, reused across tracks.
#[derive(Default)]
struct Scratch {
    patch: Vec<f32>,
    tmpl: Vec<f32>,
    gx: Vec<f32>,
    gy: Vec<f32>,
    tn: Vec<f32>,
}

/// A refined track: its pixel in the current image and how much its window there still
/// looks like the warped anchor patch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Refined {
    pub uv: [f64; 2],
    /// Zero-mean normalised cross-correlation of the two windows (in [-1, 1]) at the last
    /// evaluated position, within the final step (below `eps`) of `uv`. A patch whose
    /// appearance changed since its anchor (e.g. a corner formed by an occluding edge
    /// over a background that slides behind it) correlates poorly even where the
    /// registration converged.
    pub zncc: f32,
    /// Root mean square (grey levels of the current image) of what the best gain and
    /// offset of the anchor patch leaves of the current window: `std(J) sqrt(1 - zncc²)`.
    /// Image noise alone gives about its own standard deviation whatever the contrast,
    /// where a low contrast alone already lowers `zncc`.
    pub residual: f32,
}

/// Mean and standard deviation (floored at 1e-3) of `v`.
fn mean_std(v: &[f32]) -> (f32, f32) {
    let n = v.len() as f64;
    let (s, ss) = v.iter().fold((0.0f64, 0.0f64), |(s, ss), &x| (s + x as f64, ss + (x as f64) * (x as f64)));
    let m = s / n;
    (m as f32, ((ss / n - m * m).max(0.0).sqrt() as f32).max(1e-3))
}

/// How a track's anchor patch is resampled into the current frame's geometry: the anchor
/// offset of the template pixel at offset `q` from the track in the current frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum PatchWarp {
    /// `M q`: `M` (row-major 2 x 2) the local affine motion's map from current-frame
    /// offsets to anchor offsets.
    Linear([f64; 4]),
    /// `M q + (H(g + q) - H(g) - J q)`: `M` (`lin`) as in `Linear`, plus what the
    /// homography `hinv` (row-major 3 x 3, current-frame pixels to anchor pixels: the
    /// camera's rotation between the two, `K R^T K^-1`) has beyond its first-order part
    /// `J` at the chained estimate `g`. Under rotation the image motion is projective:
    /// across a 21-pixel window its second-order part reaches a tenth of a pixel after
    /// 40 degrees of turn, which an affine warp leaves as a bias of the registration; the
    /// first-order part stays the neighbours' fit, which also holds the parallax.
    Projective { hinv: [f64; 9], lin: [f64; 4] },
}

/// One track: `a` its anchor pixel, `warp` the anchor patch's warp, `guess` the chained
/// estimate. None when it fails.
///
/// Both windows are normalised to mean 128 and standard deviation 40 over the window
/// itself, the current one at every iteration (the statistics then always cover the same
/// part of the scene as the template's); the update uses running sums, so the
/// normalisation costs one pass.
#[inline(always)]
fn refine_one(anchor: &GrayImage, current: &GrayImage, a: [f64; 2], warp: &PatchWarp, guess: [f64; 2], p: &RefineParams, sc: &mut Scratch) -> Option<Refined> {
    let hw = (p.win / 2) as isize;
    let e = hw + 1; // one more pixel around the window for the gradients
    let side = (2 * e + 1) as usize;
    let (ax, ay) = (a[0] as f32, a[1] as f32);
    sc.patch.clear();
    let ef = e as f32;
    let inside = |lo: [f32; 2], hi: [f32; 2]| {
        lo[0].floor() >= 1.0 && lo[1].floor() >= 1.0 && hi[0].floor() + 2.0 < anchor.width as f32 && hi[1].floor() + 2.0 < anchor.height as f32
    };
    match *warp {
        PatchWarp::Linear(ainv) => {
            let m = ainv.map(|v| v as f32);
            // The affine map's extremes over the square are at its corners: when they (and
            // the next pixel) are inside the anchor, no sample needs the border.
            let (rx, ry) = ((m[0].abs() + m[1].abs()) * ef, (m[2].abs() + m[3].abs()) * ef);
            let inside_anchor = inside([ax - rx, ay - ry], [ax + rx, ay + ry]);
            for r in -e..=e {
                let qy = r as f32;
                for c in -e..=e {
                    let qx = c as f32;
                    let (x, y) = (ax + m[0] * qx + m[1] * qy, ay + m[2] * qx + m[3] * qy);
                    sc.patch.push(if inside_anchor { anchor.bilinear_inside(x, y) } else { anchor.bilinear(x, y) });
                }
            }
        }
        PatchWarp::Projective { hinv: hm, lin } => {
            // h(q) = H [g + q, 1] is linear in q; the offset is L (h(q)/h_z(q) - h(0)/h_z(0)).
            let hg = [
                hm[0] * guess[0] + hm[1] * guess[1] + hm[2],
                hm[3] * guess[0] + hm[4] * guess[1] + hm[5],
                hm[6] * guess[0] + hm[7] * guess[1] + hm[8],
            ];
            if !(hg.iter().all(|v| v.is_finite()) && hg[2] > 0.0) {
                return None;
            }
            let p0 = [hg[0] / hg[2], hg[1] / hg[2]];
            // The homography's Jacobian at g: its first-order part, which `lin` replaces.
            let jac = [
                (hm[0] - p0[0] * hm[6]) / hg[2],
                (hm[1] - p0[0] * hm[7]) / hg[2],
                (hm[3] - p0[1] * hm[6]) / hg[2],
                (hm[4] - p0[1] * hm[7]) / hg[2],
            ];
            let offset = |qx: f64, qy: f64| -> Option<[f32; 2]> {
                let hz = hg[2] + hm[6] * qx + hm[7] * qy;
                if hz <= 0.0 {
                    return None;
                }
                let (dx, dy) = ((hg[0] + hm[0] * qx + hm[1] * qy) / hz - p0[0], (hg[1] + hm[3] * qx + hm[4] * qy) / hz - p0[1]);
                let (rx, ry) = (dx - jac[0] * qx - jac[1] * qy, dy - jac[2] * qx - jac[3] * qy);
                Some([(lin[0] * qx + lin[1] * qy + rx) as f32, (lin[2] * qx + lin[3] * qy + ry) as f32])
            };
            // A homography maps the square onto a convex quadrilateral (h_z > 0 over it):
            // its extremes are at the corners.
            let (mut lo, mut hi) = ([f32::INFINITY; 2], [f32::NEG_INFINITY; 2]);
            for (qx, qy) in [(-ef, -ef), (ef, -ef), (-ef, ef), (ef, ef)] {
                let o = offset(qx as f64, qy as f64)?;
                for k in 0..2 {
                    lo[k] = lo[k].min(o[k]);
                    hi[k] = hi[k].max(o[k]);
                }
            }
            let inside_anchor = inside([ax + lo[0], ay + lo[1]], [ax + hi[0], ay + hi[1]]);
            for r in -e..=e {
                for c in -e..=e {
                    let o = offset(c as f64, r as f64)?;
                    let (x, y) = (ax + o[0], ay + o[1]);
                    sc.patch.push(if inside_anchor { anchor.bilinear_inside(x, y) } else { anchor.bilinear(x, y) });
                }
            }
        }
    }
    let t = |r: isize, c: isize| sc.patch[((r + e) as usize) * side + (c + e) as usize];
    sc.tmpl.clear();
    sc.gx.clear();
    sc.gy.clear();
    for r in -hw..=hw {
        for c in -hw..=hw {
            sc.tmpl.push(t(r, c));
            sc.gx.push((3.0 * (t(r - 1, c + 1) - t(r - 1, c - 1) + t(r + 1, c + 1) - t(r + 1, c - 1)) + 10.0 * (t(r, c + 1) - t(r, c - 1))) / 32.0);
            sc.gy.push((3.0 * (t(r + 1, c - 1) - t(r - 1, c - 1) + t(r + 1, c + 1) - t(r - 1, c + 1)) + 10.0 * (t(r + 1, c) - t(r - 1, c))) / 32.0);
        }
    }
    let (mt, sdt) = mean_std(&sc.tmpl);
    let gain_t = NORM_STD / sdt;
    let (mut g11, mut g12, mut g22) = (0.0f32, 0.0f32, 0.0f32);
    let (mut sgx, mut sgy, mut stgx, mut stgy) = (0.0f32, 0.0f32, 0.0f32, 0.0f32);
    sc.tn.clear();
    for k in 0..sc.tmpl.len() {
        let (gx, gy) = (sc.gx[k] * gain_t, sc.gy[k] * gain_t);
        let tn = (sc.tmpl[k] - mt) * gain_t + NORM_MEAN;
        sc.gx[k] = gx;
        sc.gy[k] = gy;
        g11 += gx * gx;
        g12 += gx * gy;
        g22 += gy * gy;
        sgx += gx;
        sgy += gy;
        stgx += tn * gx;
        stgy += tn * gy;
        sc.tn.push(tn - NORM_MEAN);
    }
    let wn = sc.tmpl.len() as f32;
    let det = g11 * g22 - g12 * g12;
    let min_eig = (g11 + g22 - ((g11 - g22) * (g11 - g22) + 4.0 * g12 * g12).sqrt()) / (2.0 * wn);
    // The template is finite (8-bit samples), so plain comparisons suffice.
    if min_eig < p.min_eig || det <= f32::EPSILON * (g11 + g22) * (g11 + g22) {
        return None;
    }

    let (w, h) = (current.width as isize, current.height as isize);
    let (mut px, mut py) = (guess[0], guess[1]);
    let mut prev = [0.0f64; 2];
    let (mut zncc, mut residual) = (0.0f32, 0.0f32);
    let margin = p.margin as f64;
    for it in 0..p.max_iter {
        let (x0, y0) = (px.floor(), py.floor());
        let (fx, fy) = ((px - x0) as f32, (py - y0) as f32);
        let (w00, w01, w10, w11) = ((1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy);
        let (bx, by) = (x0 as isize - hw, y0 as isize - hw);
        let inside = bx >= 0 && by >= 0 && bx + 2 * hw + 1 < w && by + 2 * hw + 1 < h;
        let (mut sj, mut sjj) = (0.0f64, 0.0f64);
        let (mut sjgx, mut sjgy, mut sjt) = (0.0f32, 0.0f32, 0.0f32);
        let mut k = 0;
        for r in 0..p.win as isize {
            for c in 0..p.win as isize {
                let (x, y) = (bx + c, by + r);
                let j = if inside {
                    let i = (y as usize) * current.width + x as usize;
                    let d = current.data;
                    w00 * d[i] as f32 + w01 * d[i + 1] as f32 + w10 * d[i + current.width] as f32 + w11 * d[i + current.width + 1] as f32
                } else {
                    w00 * current.at(x, y) + w01 * current.at(x + 1, y) + w10 * current.at(x, y + 1) + w11 * current.at(x + 1, y + 1)
                };
                sj += j as f64;
                sjj += (j as f64) * (j as f64);
                sjgx += j * sc.gx[k];
                sjgy += j * sc.gy[k];
                sjt += j * sc.tn[k];
                k += 1;
            }
        }
        let mj = sj / wn as f64;
        let sdj = ((sjj / wn as f64 - mj * mj).max(0.0).sqrt() as f32).max(1e-3);
        let (gj, mj) = (NORM_STD / sdj, mj as f32);
        // The zero-mean template sums to zero, so Σ J (T - mean T) is the covariance.
        zncc = (sjt / (wn * sdj * NORM_STD)).clamp(-1.0, 1.0);
        residual = sdj * (1.0 - zncc * zncc).max(0.0).sqrt();
        // Σ (normalised J − normalised T) ∇T, from the running sums.
        let b1 = gj * (sjgx - mj * sgx) + NORM_MEAN * sgx - stgx;
        let b2 = gj * (sjgy - mj * sgy) + NORM_MEAN * sgy - stgy;
        let d = [(-(g22 * b1 - g12 * b2) / det) as f64, (-(g11 * b2 - g12 * b1) / det) as f64];
        if !(d[0].is_finite() && d[1].is_finite()) {
            return None;
        }
        px += d[0];
        py += d[1];
        if (px - guess[0]).abs() > margin || (py - guess[1]).abs() > margin {
            return None;
        }
        if d[0] * d[0] + d[1] * d[1] <= (p.eps * p.eps) as f64 {
            break;
        }
        // OpenCV's guard against oscillation: a step that undoes the last one is halved.
        if it > 0 && (d[0] + prev[0]).abs() < 0.01 && (d[1] + prev[1]).abs() < 0.01 {
            px -= 0.5 * d[0];
            py -= 0.5 * d[1];
            break;
        }
        prev = d;
    }
    Some(Refined { uv: [px, py], zncc, residual })
}

fn check_tracks(num_anchors: usize, anchor_of: &[usize], n: usize, other: &[(&str, usize)], params: &RefineParams) -> Result<()> {
    params.validate()?;
    if anchor_of.len() != n {
        return Err(Error::invalid("anchor_of", format!("{n} rows (one per anchor_uv row), got {}", anchor_of.len())));
    }
    for (name, len) in other {
        if *len != n {
            return Err(Error::invalid(*name, format!("{n} rows (one per anchor_uv row), got {len}")));
        }
    }
    if let Some(i) = anchor_of.iter().position(|&a| a >= num_anchors) {
        return Err(Error::invalid("anchor_of", format!("indices in [0, {num_anchors}); entry {i} is {}", anchor_of[i])));
    }
    Ok(())
}

with_avx2_twin! {
/// `refine_one` into `out` (the form the twin macro takes): the per-track loops compiled
/// for AVX2 where the CPU has it, with results bit for bit those of the baseline build.
#[allow(clippy::too_many_arguments)]
fn refine_one_into<>(anchor: &GrayImage, current: &GrayImage, a: [f64; 2], warp: &PatchWarp, guess: [f64; 2], p: &RefineParams, sc: &mut Scratch, out: &mut Option<Refined>) {
    *out = refine_one(anchor, current, a, warp, guess, p, sc);
}
twin refine_one_avx2, dispatch refine_one_dispatch;
}

/// The per-track refinement of validated rows (the homographies of `warps` finite),
/// parallel over tracks.
fn refine_rows(anchors: &[GrayImage], current: &GrayImage, anchor_of: &[usize], anchor_uv: &[[f64; 2]], warps: &[PatchWarp], guess: &[[f64; 2]], params: &RefineParams) -> Vec<Option<Refined>> {
    (0..anchor_uv.len())
        .into_par_iter()
        .map_init(Scratch::default, |scratch, i| {
            // The homographies are checked once per anchor image, by the caller.
            let (PatchWarp::Linear(m) | PatchWarp::Projective { lin: m, .. }) = &warps[i];
            let finite = anchor_uv[i].iter().chain(m).chain(&guess[i]).all(|v| v.is_finite());
            let mut out = None;
            if finite {
                refine_one_dispatch(&anchors[anchor_of[i]], current, anchor_uv[i], &warps[i], guess[i], params, scratch, &mut out);
            }
            out
        })
        .collect()
}

/// Refines every track with a given local motion: track i has anchor image
/// `anchors[anchor_of[i]]`, pixel `anchor_uv[i]` there, `ainv[i]` the row-major linear map
/// from offsets in `current` to offsets in its anchor, and chained estimate `guess[i]` in
/// `current`. Entry i is None where the track fails: a non-finite input, a flat patch, or
/// an estimate that leaves the search range.
pub fn refine_affine(anchors: &[GrayImage], current: &GrayImage, anchor_of: &[usize], anchor_uv: &[[f64; 2]], ainv: &[[f64; 4]], guess: &[[f64; 2]], params: &RefineParams) -> Result<Vec<Option<Refined>>> {
    check_tracks(anchors.len(), anchor_of, anchor_uv.len(), &[("ainv", ainv.len()), ("guess", guess.len())], params)?;
    let warps: Vec<PatchWarp> = ainv.iter().map(|&m| PatchWarp::Linear(m)).collect();
    Ok(refine_rows(anchors, current, anchor_of, anchor_uv, &warps, guess, params))
}

/// A uniform grid over 2-D points (the finite ones) for exact k-nearest-neighbour queries,
/// with about `per_cell` points in a cell (a brute-force search is O(n²) per frame).
struct Grid {
    origin: [f64; 2],
    cell: f64,
    size: [usize; 2],
    /// Points of cell `c` (row-major): `items[start[c]..start[c + 1]]`.
    start: Vec<usize>,
    items: Vec<usize>,
}

impl Grid {
    fn new(p: &[[f64; 2]], per_cell: f64) -> Grid {
        let finite: Vec<usize> = (0..p.len()).filter(|&i| p[i][0].is_finite() && p[i][1].is_finite()).collect();
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for &i in &finite {
            for a in 0..2 {
                lo[a] = lo[a].min(p[i][a]);
                hi[a] = hi[a].max(p[i][a]);
            }
        }
        if finite.is_empty() {
            lo = [0.0; 2];
            hi = [0.0; 2];
        }
        let span = [(hi[0] - lo[0]).max(1e-9), (hi[1] - lo[1]).max(1e-9)];
        // At most 512 cells a side, whatever the spread of the points.
        let mut cell = (span[0] * span[1] * per_cell / finite.len().max(1) as f64).sqrt();
        cell = cell.max(span[0] / 511.0).max(span[1] / 511.0).max(1e-9);
        let size = [(span[0] / cell) as usize + 1, (span[1] / cell) as usize + 1];
        let mut grid = Grid { origin: lo, cell, size, start: vec![0; size[0] * size[1] + 1], items: vec![0; finite.len()] };
        let cells: Vec<usize> = finite.iter().map(|&i| grid.cell_of(p[i]).1).collect();
        for &c in &cells {
            grid.start[c + 1] += 1;
        }
        for c in 0..size[0] * size[1] {
            grid.start[c + 1] += grid.start[c];
        }
        let mut fill = grid.start.clone();
        for (&i, &c) in finite.iter().zip(&cells) {
            grid.items[fill[c]] = i;
            fill[c] += 1;
        }
        grid
    }

    /// ((column, row), row-major cell index) of a finite point, clamped to the grid.
    fn cell_of(&self, q: [f64; 2]) -> ([usize; 2], usize) {
        let cx = (((q[0] - self.origin[0]) / self.cell) as usize).min(self.size[0] - 1);
        let cy = (((q[1] - self.origin[1]) / self.cell) as usize).min(self.size[1] - 1);
        ([cx, cy], cy * self.size[0] + cx)
    }

    /// The `k` points nearest to point `i` (itself included) into `out` as (squared
    /// distance, index), nearest first (ties by index). False where `i` is not finite or
    /// fewer than `k` points are.
    fn k_nearest(&self, p: &[[f64; 2]], i: usize, k: usize, out: &mut Vec<(f64, usize)>) -> bool {
        out.clear();
        let q = p[i];
        if !(q[0].is_finite() && q[1].is_finite()) || self.items.len() < k {
            return false;
        }
        let ([cx, cy], _) = self.cell_of(q);
        let (cx, cy) = (cx as isize, cy as isize);
        let (w, h) = (self.size[0] as isize, self.size[1] as isize);
        let cmp = |a: &(f64, usize), b: &(f64, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        for r in 0isize.. {
            // The cells at Chebyshev distance r from the query's cell.
            let mut visit = |x: isize, y: isize| {
                let c = (y * w + x) as usize;
                for &j in &self.items[self.start[c]..self.start[c + 1]] {
                    let (dx, dy) = (p[j][0] - q[0], p[j][1] - q[1]);
                    out.push((dx * dx + dy * dy, j));
                }
            };
            for y in (cy - r).max(0)..=(cy + r).min(h - 1) {
                if y == cy - r || y == cy + r {
                    for x in (cx - r).max(0)..=(cx + r).min(w - 1) {
                        visit(x, y);
                    }
                } else {
                    // Rows inside the ring: only its two side cells.
                    if cx - r >= 0 {
                        visit(cx - r, y);
                    }
                    if cx + r < w {
                        visit(cx + r, y);
                    }
                }
            }
            let covered = cx - r <= 0 && cy - r <= 0 && cx + r >= w - 1 && cy + r >= h - 1;
            if out.len() >= k {
                out.select_nth_unstable_by(k - 1, cmp);
                // Any point not seen yet is more than r cells away from the query.
                let reach = r as f64 * self.cell;
                if covered || out[k - 1].0 <= reach * reach {
                    break;
                }
            } else if covered {
                break;
            }
        }
        out.truncate(k);
        out.sort_unstable_by(cmp);
        true
    }
}

/// Row-major linear part `[a b; c d]` of the motion around each track from `src` (its
/// anchor pixels) to `dst` (its chained estimates): least squares of `dst_j - dst_i ≈
/// A (src_j - src_i) + t` over the track's `k` nearest tracks in `src` (itself included).
/// Identity where there are fewer than 6 tracks, or where the fit is not finite or its
/// determinant is outside (0.25, 4) (a degenerate or implausible neighbourhood).
pub fn local_affines(src: &[[f64; 2]], dst: &[[f64; 2]], k: usize) -> Vec<[f64; 4]> {
    const IDENTITY: [f64; 4] = [1.0, 0.0, 0.0, 1.0];
    let n = src.len();
    if n < 6 || dst.len() != n || k < 3 {
        return vec![IDENTITY; n];
    }
    let k = k.min(n);
    let grid = Grid::new(src, 2.0);
    (0..n)
        .into_par_iter()
        .map_init(Vec::<(f64, usize)>::new, |order, i| {
            if !grid.k_nearest(src, i, k, order) {
                return IDENTITY;
            }
            // Normal equations of [x y 1] -> [u v] (a 3 x 3 system, two right-hand sides),
            // damped by 1e-6 as a guard against coincident neighbours.
            let mut m = [[0.0f64; 3]; 3];
            let mut r = [[0.0f64; 2]; 3];
            for &(_, j) in &order[..k] {
                let x = [src[j][0] - src[i][0], src[j][1] - src[i][1], 1.0];
                let y = [dst[j][0] - dst[i][0], dst[j][1] - dst[i][1]];
                for a in 0..3 {
                    for b in 0..3 {
                        m[a][b] += x[a] * x[b];
                    }
                    r[a][0] += x[a] * y[0];
                    r[a][1] += x[a] * y[1];
                }
            }
            for (a, row) in m.iter_mut().enumerate() {
                row[a] += 1e-6;
            }
            let mat = nalgebra::Matrix3::from_fn(|a, b| m[a][b]);
            let rhs = nalgebra::Matrix3x2::from_fn(|a, b| r[a][b]);
            match mat.lu().solve(&rhs) {
                // sol rows: coefficients of x, y, 1; columns: u, v. A = sol[:2]^T.
                Some(sol) => {
                    let a = [sol[(0, 0)], sol[(1, 0)], sol[(0, 1)], sol[(1, 1)]];
                    let det = a[0] * a[3] - a[1] * a[2];
                    if a.iter().all(|v| v.is_finite()) && det > 0.25 && det < 4.0 {
                        a
                    } else {
                        IDENTITY
                    }
                }
                None => IDENTITY,
            }
        })
        .collect()
}

/// The tracks of one frame against all their anchor images, as [`refine_affine`], with
/// the local affine motion of each track fitted over its `neighbours` nearest tracks of the
/// same anchor image ([`local_affines`]).
///
/// With `homographies` (one per anchor image: current-frame pixels to anchor pixels, e.g.
/// the rotation between them) each patch's warp also has its anchor's homography beyond
/// first order ([`PatchWarp::Projective`]).
#[allow(clippy::too_many_arguments)]
pub fn refine_tracks(anchors: &[GrayImage], current: &GrayImage, anchor_of: &[usize], anchor_uv: &[[f64; 2]], guess: &[[f64; 2]], neighbours: usize, homographies: Option<&[[f64; 9]]>, params: &RefineParams) -> Result<Vec<Option<Refined>>> {
    check_tracks(anchors.len(), anchor_of, anchor_uv.len(), &[("guess", guess.len())], params)?;
    if neighbours < 3 {
        return Err(Error::invalid("neighbours", format!("an integer >= 3, got {neighbours}")));
    }
    let mut groups: Vec<Vec<usize>> = vec![Vec::new(); anchors.len()];
    for (i, &a) in anchor_of.iter().enumerate() {
        groups[a].push(i);
    }
    if let Some(hs) = homographies {
        if hs.len() != anchors.len() {
            return Err(Error::invalid("homographies", format!("one per anchor image ({}), got {}", anchors.len(), hs.len())));
        }
        if let Some(k) = hs.iter().position(|h| !h.iter().all(|v| v.is_finite())) {
            return Err(Error::invalid("homographies", format!("finite values; entry {k} is not")));
        }
    }
    let fits: Vec<Vec<[f64; 4]>> = groups
        .par_iter()
        .map(|idx| {
            let src: Vec<[f64; 2]> = idx.iter().map(|&i| anchor_uv[i]).collect();
            let dst: Vec<[f64; 2]> = idx.iter().map(|&i| guess[i]).collect();
            local_affines(&src, &dst, neighbours)
        })
        .collect();
    let mut warps = vec![PatchWarp::Linear([1.0, 0.0, 0.0, 1.0]); anchor_uv.len()];
    for (a, (idx, fit)) in groups.iter().zip(fits).enumerate() {
        for (&i, m) in idx.iter().zip(fit) {
            let det = m[0] * m[3] - m[1] * m[2];
            let lin = [m[3] / det, -m[1] / det, -m[2] / det, m[0] / det];
            warps[i] = match homographies {
                Some(hs) => PatchWarp::Projective { hinv: hs[a], lin },
                None => PatchWarp::Linear(lin),
            };
        }
    }
    Ok(refine_rows(anchors, current, anchor_of, anchor_uv, &warps, guess, params))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A smooth textured image: sum of sinusoids (well-conditioned gradients everywhere).
    fn texture(w: usize, h: usize, shift: [f64; 2], lin: [f64; 4], gain: f64, offset: f64) -> Vec<u8> {
        let mut out = vec![0u8; w * h];
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        for y in 0..h {
            for x in 0..w {
                // Sample the reference pattern at the pre-image of (x, y) under
                // x' = c + L (x - c) + shift.
                let (u, v) = (x as f64 - cx - shift[0], y as f64 - cy - shift[1]);
                let det = lin[0] * lin[3] - lin[1] * lin[2];
                let (px, py) = ((lin[3] * u - lin[1] * v) / det, (-lin[2] * u + lin[0] * v) / det);
                let f = 0.5 + 0.2 * (px * 0.21).sin() * (py * 0.17).cos() + 0.15 * ((px + py) * 0.13).sin()
                    + 0.1 * (px * 0.07 - py * 0.11).cos();
                out[y * w + x] = (offset + gain * 255.0 * f).round().clamp(0.0, 255.0) as u8;
            }
        }
        out
    }

    #[test]
    fn the_avx2_twin_gives_the_baseline_builds_tracks_bit_for_bit() {
        // Both warps, tracks inside and at the border (the border path samples `at`), a
        // guess that converges and one that leaves the search range.
        let (w, h) = (160, 120);
        let lin = [1.04, 0.03, -0.02, 0.98];
        let a = texture(w, h, [0.0, 0.0], [1.0, 0.0, 0.0, 1.0], 1.0, 0.0);
        let b = texture(w, h, [2.2, -1.4], lin, 0.8, 12.0);
        let (ia, ib) = (GrayImage::new(&a, w, h, "anchor").unwrap(), GrayImage::new(&b, w, h, "current").unwrap());
        let pts: Vec<[f64; 2]> = (0..60).map(|i| [2.0 + (i as f64 * 37.3) % 156.0, 2.0 + (i as f64 * 23.9) % 116.0]).collect();
        let guess: Vec<[f64; 2]> = pts.iter().enumerate().map(|(i, p)| [p[0] + 2.9, p[1] - 1.1 + if i == 7 { 9.0 } else { 0.0 }]).collect();
        let anchor_of = vec![0usize; pts.len()];
        let hinv = yaw_homography(150.0, [80.0, 60.0], -0.05);
        let run = |baseline, homographies: Option<&[[f64; 9]]>| {
            crate::simd::set_baseline_only(baseline);
            let out = refine_tracks(std::slice::from_ref(&ia), &ib, &anchor_of, &pts, &guess, 8, homographies, &RefineParams::default());
            crate::simd::set_baseline_only(false);
            out.unwrap()
        };
        for homographies in [None, Some(&[hinv][..])] {
            let (twin, baseline) = (run(false, homographies), run(true, homographies));
            assert!(twin.iter().filter(|t| t.is_some()).count() > 30);
            assert!(twin.iter().any(|t| t.is_none()));
            for (t, b) in twin.iter().zip(&baseline) {
                let bits = |r: &Option<Refined>| r.map(|r| (r.uv[0].to_bits(), r.uv[1].to_bits(), r.zncc.to_bits(), r.residual.to_bits()));
                assert_eq!(bits(t), bits(b));
            }
        }
    }

    #[test]
    fn recovers_a_known_affine_motion_from_a_drifted_guess() {
        let (w, h) = (160, 120);
        let lin = [1.06, 0.05, -0.04, 0.97];
        let shift = [3.3, -2.6];
        let a = texture(w, h, [0.0, 0.0], [1.0, 0.0, 0.0, 1.0], 1.0, 0.0);
        // The current image is also darker and lower in contrast (exposure).
        let b = texture(w, h, shift, lin, 0.7, 20.0);
        let (ia, ib) = (GrayImage::new(&a, w, h, "anchor").unwrap(), GrayImage::new(&b, w, h, "current").unwrap());
        let det = lin[0] * lin[3] - lin[1] * lin[2];
        let ainv = [lin[3] / det, -lin[1] / det, -lin[2] / det, lin[0] / det];
        let pts = [[60.0, 50.0], [90.5, 70.25], [75.0, 40.0], [100.0, 60.0]];
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let truth: Vec<[f64; 2]> = pts
            .iter()
            .map(|p| {
                let (u, v) = (p[0] - cx, p[1] - cy);
                [cx + lin[0] * u + lin[1] * v + shift[0], cy + lin[2] * u + lin[3] * v + shift[1]]
            })
            .collect();
        let guess: Vec<[f64; 2]> = truth.iter().map(|t| [t[0] + 1.7, t[1] - 1.2]).collect();
        let out = refine_affine(&[ia], &ib, &[0; 4], &pts, &[ainv; 4], &guess, &RefineParams::default()).unwrap();
        for (o, t) in out.iter().zip(&truth) {
            let o = o.expect("refined").uv;
            let e = ((o[0] - t[0]).powi(2) + (o[1] - t[1]).powi(2)).sqrt();
            assert!(e < 0.03, "error {e} px at {t:?}");
        }
    }

    /// The reference pattern of [`texture`] seen through a homography: pixel x of the
    /// image shows the pattern at `hinv(x)` (row-major 3 x 3).
    fn texture_through(w: usize, h: usize, hinv: &[f64; 9]) -> Vec<u8> {
        let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
        let mut out = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let (px, py) = (x as f64, y as f64);
                let z = hinv[6] * px + hinv[7] * py + hinv[8];
                let (u, v) = ((hinv[0] * px + hinv[1] * py + hinv[2]) / z - cx, (hinv[3] * px + hinv[4] * py + hinv[5]) / z - cy);
                let f = 0.5 + 0.2 * (u * 0.21).sin() * (v * 0.17).cos() + 0.15 * ((u + v) * 0.13).sin() + 0.1 * (u * 0.07 - v * 0.11).cos();
                out[y * w + x] = (255.0 * f).round().clamp(0.0, 255.0) as u8;
            }
        }
        out
    }

    /// `K R_y(angle) K^-1` (row-major) of a camera turning about its y axis.
    fn yaw_homography(f: f64, c: [f64; 2], angle: f64) -> [f64; 9] {
        let k = nalgebra::Matrix3::new(f, 0.0, c[0], 0.0, f, c[1], 0.0, 0.0, 1.0);
        let (s, co) = angle.sin_cos();
        let r = nalgebra::Matrix3::new(co, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, co);
        let h = k * r * k.try_inverse().unwrap();
        let h = h / h[(2, 2)];
        std::array::from_fn(|i| h[(i / 3, i % 3)])
    }

    fn apply(h: &[f64; 9], p: [f64; 2]) -> [f64; 2] {
        let z = h[6] * p[0] + h[7] * p[1] + h[8];
        [(h[0] * p[0] + h[1] * p[1] + h[2]) / z, (h[3] * p[0] + h[4] * p[1] + h[5]) / z]
    }

    #[test]
    fn the_rotation_homography_removes_the_bias_of_an_affine_warp_under_a_turn() {
        // A camera turning by 25 degrees (f = 150 px): the image motion is projective, and
        // the best affine warp at each track (the homography's Jacobian there) leaves its
        // second-order part over the window.
        let (w, h) = (320, 240);
        let (f, c) = (150.0, [160.0, 120.0]);
        let hinv = yaw_homography(f, c, -25f64.to_radians()); // current pixels -> anchor pixels
        let hfwd = yaw_homography(f, c, 25f64.to_radians());
        let anchor = texture(w, h, [0.0, 0.0], [1.0, 0.0, 0.0, 1.0], 1.0, 0.0);
        let current = texture_through(w, h, &hinv);
        let (ia, ic) = (GrayImage::new(&anchor, w, h, "anchor").unwrap(), GrayImage::new(&current, w, h, "current").unwrap());
        let pts: Vec<[f64; 2]> = [[60.0, 60.0], [75.5, 120.25], [90.0, 180.0], [110.0, 90.0], [50.0, 150.0]].to_vec();
        let truth: Vec<[f64; 2]> = pts.iter().map(|&p| apply(&hfwd, p)).collect();
        let guess: Vec<[f64; 2]> = truth.iter().map(|t| [t[0] + 0.8, t[1] - 0.6]).collect();
        let jacobian = |p: [f64; 2]| {
            let z = hinv[6] * p[0] + hinv[7] * p[1] + hinv[8];
            let q = apply(&hinv, p);
            [(hinv[0] - q[0] * hinv[6]) / z, (hinv[1] - q[0] * hinv[7]) / z, (hinv[3] - q[1] * hinv[6]) / z, (hinv[4] - q[1] * hinv[7]) / z]
        };
        let linear: Vec<PatchWarp> = truth.iter().map(|&t| PatchWarp::Linear(jacobian(t))).collect();
        let projective: Vec<PatchWarp> = truth.iter().map(|&t| PatchWarp::Projective { hinv, lin: jacobian(t) }).collect();
        let params = RefineParams::default();
        let err = |warps: &[PatchWarp]| -> Vec<f64> {
            refine_rows(&[ia], &ic, &[0; 5], &pts, warps, &guess, &params)
                .iter()
                .zip(&truth)
                .map(|(o, t)| {
                    let o = o.expect("refined").uv;
                    ((o[0] - t[0]).powi(2) + (o[1] - t[1]).powi(2)).sqrt()
                })
                .collect()
        };
        let (e_lin, e_proj) = (err(&linear), err(&projective));
        let worst = |e: &[f64]| e.iter().cloned().fold(0.0, f64::max);
        assert!(worst(&e_proj) < 0.02, "projective warp errors {e_proj:?}");
        assert!(worst(&e_lin) > 3.0 * worst(&e_proj), "affine {e_lin:?} vs projective {e_proj:?}");
        // The identity homography adds nothing to the affine warp.
        let identity = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let plain: Vec<PatchWarp> = truth.iter().map(|&t| PatchWarp::Projective { hinv: identity, lin: jacobian(t) }).collect();
        for (a, b) in err(&plain).iter().zip(&e_lin) {
            assert!((a - b).abs() < 1e-4, "{a} vs {b}");
        }
    }

    /// Two layers side by side, the right one (the background behind an occluding edge)
    /// sliding against the left between the images: a window across the edge still
    /// converges, but what the best gain and offset leave of it is far above the noise a
    /// window inside one layer shows.
    #[test]
    fn a_window_across_an_occluding_edge_leaves_a_large_residual() {
        let (w, h) = (96, 64);
        let id = [1.0, 0.0, 0.0, 1.0];
        let layers = |fg: [f64; 2], bg: [f64; 2]| -> Vec<u8> {
            let (a, b) = (texture(w, h, fg, id, 0.8, 10.0), texture(w, h, bg, [0.9, 0.0, 0.0, 0.9], 0.8, 20.0));
            (0..w * h).map(|i| if i % w < w / 2 { a[i] } else { b[i] }).collect()
        };
        let (anchor, current) = (layers([0.0, 0.0], [0.0, 0.0]), layers([1.0, 0.5], [-2.0, 0.5]));
        let (ia, ic) = (GrayImage::new(&anchor, w, h, "anchor").unwrap(), GrayImage::new(&current, w, h, "current").unwrap());
        // Inside the left layer, and on the edge (x = 48).
        let pts = [[24.0, 32.0], [48.0, 32.0]];
        let guess = [[25.0, 32.5], [48.5, 32.5]];
        let out = refine_affine(&[ia], &ic, &[0, 0], &pts, &[id, id], &guess, &RefineParams::default()).unwrap();
        let (inside, edge) = (out[0].expect("inside converges"), out[1].expect("edge converges"));
        assert!((inside.uv[0] - 25.0).abs() < 0.02 && (inside.uv[1] - 32.5).abs() < 0.02, "{inside:?}");
        assert!(inside.residual < 1.0 && inside.zncc > 0.99, "{inside:?}");
        assert!(edge.residual > 10.0 * inside.residual && edge.zncc < inside.zncc, "{edge:?} vs {inside:?}");
    }

    #[test]
    fn flat_patches_and_bad_rows_fail_and_bad_parameters_are_errors() {
        let (w, h) = (64, 64);
        let flat = vec![100u8; w * h];
        let img = GrayImage::new(&flat, w, h, "anchor").unwrap();
        let id = [1.0, 0.0, 0.0, 1.0];
        let out = refine_affine(&[img], &img, &[0], &[[30.0, 30.0]], &[id], &[[30.0, 30.0]], &RefineParams::default()).unwrap();
        assert_eq!(out, vec![None]);
        let tex = texture(w, h, [0.0, 0.0], id, 1.0, 0.0);
        let t = GrayImage::new(&tex, w, h, "anchor").unwrap();
        let out = refine_affine(&[t], &t, &[0, 0], &[[f64::NAN, 30.0], [30.0, 30.0]], &[id, id], &[[30.0, 30.0], [30.2, 29.9]], &RefineParams::default()).unwrap();
        assert!(out[0].is_none());
        let Refined { uv: o, zncc, .. } = out[1].unwrap();
        assert!(zncc > 0.999, "the same image correlates perfectly: {zncc}");
        assert!((o[0] - 30.0).abs() < 0.02 && (o[1] - 30.0).abs() < 0.02, "{o:?}");
        assert!(refine_affine(&[t], &t, &[0], &[[1.0, 1.0]], &[], &[[1.0, 1.0]], &RefineParams::default()).is_err());
        let even = RefineParams { win: 20, ..RefineParams::default() };
        assert!(refine_affine(&[t], &t, &[], &[], &[], &[], &even).is_err());
        assert!(GrayImage::new(&tex, w + 1, h, "anchor").is_err());
    }

    /// The brute-force k nearest (squared distance, index), nearest first, ties by index.
    fn brute_nearest(p: &[[f64; 2]], i: usize, k: usize) -> Vec<(f64, usize)> {
        let mut all: Vec<(f64, usize)> = (0..p.len())
            .filter(|&j| p[j][0].is_finite() && p[j][1].is_finite())
            .map(|j| ((p[j][0] - p[i][0]).powi(2) + (p[j][1] - p[i][1]).powi(2), j))
            .collect();
        all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
        all.truncate(k);
        all
    }

    #[test]
    fn grid_neighbours_equal_the_brute_force_ones() {
        let mut rng = crate::rng::SplitMix64::new(7);
        let mut uniform = |scale: f64| (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64 * scale;
        // Spread out, clustered with exact duplicates, one far outlier and non-finite rows.
        let mut p: Vec<[f64; 2]> = (0..400).map(|_| [uniform(640.0), uniform(480.0)]).collect();
        p.extend((0..60).map(|_| [300.0 + uniform(2.0), 200.0 + uniform(2.0)]));
        p.extend([[301.0, 201.0]; 5]);
        p.push([1.0e6, -3.0e5]);
        p.push([f64::NAN, 10.0]);
        p.push([5.0, f64::INFINITY]);
        let grid = Grid::new(&p, 2.0);
        let mut out = Vec::new();
        for k in [1, 3, 8, 20] {
            for i in 0..p.len() {
                let finite = p[i][0].is_finite() && p[i][1].is_finite();
                assert_eq!(grid.k_nearest(&p, i, k, &mut out), finite);
                if finite {
                    let want = brute_nearest(&p, i, k);
                    // Same distances; the same points except among ties at the k-th.
                    let d: Vec<f64> = out.iter().map(|o| o.0).collect();
                    let dw: Vec<f64> = want.iter().map(|o| o.0).collect();
                    assert_eq!(d, dw, "point {i}, k {k}");
                    assert_eq!(out[0], (0.0, out[0].1));
                }
            }
        }
        // Fewer finite points than k.
        assert!(!Grid::new(&p[..4], 2.0).k_nearest(&p[..4], 0, 5, &mut out));
    }
}
