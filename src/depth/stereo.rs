//! Semi-global stereo matching on rectified pairs (pure: buffers in, depth out).
//!
//! Pipeline: census transform of both grey views (by default the sparse, checkerboard half of
//! a 9x7 window: 32 bits), matching cost per (pixel, disparity) = census Hamming distance plus
//! a weighted, capped difference of the horizontal Sobel responses, semi-global aggregation
//! along 4, 5 or 8 paths, winner-take-all with a parabola sub-pixel fit, a uniqueness
//! (cost-margin) test, a left-right check against each right pixel's cheapest claimant, a
//! speckle filter, a 3x3 median and finally `depth = fx * baseline / disparity`.
//!
//! Coarse to fine ([`StereoConfig::auto_range`], [`StereoConfig::band`]): a 4x-reduced pair
//! is matched over the whole range first, and each full-resolution pixel then searches only
//! a band of 8 disparities centred on what the reduced matches around it found (tSGM's
//! per-pixel range), so the aggregation works on one 8-lane vector per pixel and path
//! instead of the frame's span (about 32 disparities on Hamlyn). Neighbours whose bands differ are read shifted (the row
//! buffers keep a band's width of padding between pixels, so the shifted read is a slice);
//! disparities outside a neighbour's band cost its minimum + P2.
//!
//! Layout and speed: costs are `(x, d)` with the disparity innermost so that every path step
//! is a contiguous run of `num_disparities` lanes the compiler vectorises; the right view's
//! codes are stored right to left per row so that one left pixel's costs read them forwards.
//! Aggregated costs are `i16`, not `u16`: the baseline x86-64 target (SSE2) has a signed
//! 16-bit minimum (`pminsw`) but no unsigned one, and the values never exceed a few thousand
//! (the config check bounds them). The default five paths ([`StereoPaths::Five`], OpenCV
//! StereoSGBM's default arrangement) run in one top-to-bottom pass per row band: each row's
//! costs, its four forward paths, then the right-to-left path with the winner-take-all fused
//! in, so no volume is stored and the working set is a few rows; bands run on rayon threads.
//! Four and eight paths run as two sweeps over stored volumes, one top-left to bottom-right
//! (left, up, up-left, up-right neighbours) and one in reverse, on two threads. All buffers
//! live in [`StereoMatcher`] and are reused, so a stream of same-sized frames allocates
//! nothing after the first.

use crate::image::{BlackBorderParams, DepthImage, Image, Mask, Rgb8Image, black_border_mask};
use rayon::prelude::*;
use thiserror::Error;

/// Errors from stereo matching.
#[derive(Debug, Error, PartialEq)]
pub enum StereoError {
    /// A configuration field is out of range.
    #[error("stereo config: {field} = {value}: expected {expected}")]
    Config {
        /// The field name.
        field: &'static str,
        /// The value given.
        value: String,
        /// What is allowed.
        expected: &'static str,
    },
    /// The two views differ in size.
    #[error(
        "stereo pair: left is {left_width}x{left_height}, right is {right_width}x{right_height}; the views must have the same size"
    )]
    SizeMismatch {
        /// Left width.
        left_width: u32,
        /// Left height.
        left_height: u32,
        /// Right width.
        right_width: u32,
        /// Right height.
        right_height: u32,
    },
    /// The image is too small for the census window or the disparity range.
    #[error("stereo pair: {width}x{height} is too small: {expected}")]
    TooSmall {
        /// Width.
        width: u32,
        /// Height.
        height: u32,
        /// What is needed.
        expected: String,
    },
    /// Focal length or baseline is not a positive finite number.
    #[error("stereo geometry: {field} = {value}: expected a positive finite number")]
    Geometry {
        /// `fx` or `baseline_m`.
        field: &'static str,
        /// The value given.
        value: f64,
    },
}

/// Which aggregation paths to use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StereoPaths {
    /// Horizontal and vertical (4 paths): about half the aggregation time.
    Four,
    /// Horizontal, vertical and the two diagonals (8 paths).
    Eight,
    /// Left-to-right, right-to-left, down, and the two downward diagonals (5 paths, OpenCV
    /// StereoSGBM's default arrangement): one top-to-bottom pass in which each row is
    /// aggregated, matched and discarded, so no cost or sum volume is stored.
    Five,
}

/// Parameters of [`StereoMatcher`].
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StereoConfig {
    /// Smallest disparity searched, pixels (>= 0). Default 0.
    pub min_disparity: u32,
    /// Number of disparities searched (2-256). Default 64 (Hamlyn 640x480 at 5.4 mm baseline
    /// reaches 64 px at about 32 mm depth).
    pub num_disparities: u32,
    /// Census window width, odd, 3-9 (width x height - 1 <= 64 bits, or with `census_sparse`
    /// the checkerboard half <= 32 bits). Default 9.
    pub census_width: u32,
    /// Census window height, odd, 3-9. Default 7.
    pub census_height: u32,
    /// Compare the centre with the checkerboard half of the window only (the neighbours an odd
    /// number of steps away, the four nearest included): 32 bits for 9x7, so the codes are
    /// `u32` and the Hamming costs twice as fast, for the same accuracy on Hamlyn (0.0303 vs
    /// 0.0299 abs_rel) and the synthetic surface (0.0131 vs 0.0129). Default true.
    pub census_sparse: bool,
    /// Weight of the gradient term of the matching cost: `cost = census Hamming distance +
    /// gradient_weight * min(|gx_left - gx_right|, 16)` with `gx` the horizontal Sobel
    /// response / 4 (OpenCV's StereoSGBM matches the same prefiltered image). 0-3; 0 = census
    /// only. Default 2: on Hamlyn abs_rel 0.0277 against 0.0303 for the census alone. (3 with
    /// `p1` 23 was 0.0003 better on the tuning pairs, but a half-pixel shift of a random
    /// texture then lands within 0.5 px for under 99 % of the pixels: not taken.)
    pub gradient_weight: u8,
    /// Aggregation paths. Default five (one pass, no volumes: about 3x faster than eight on
    /// Hamlyn for 0.0005 more abs_rel).
    pub paths: StereoPaths,
    /// Penalty for a 1-pixel disparity change between neighbours (cost units = census bits).
    /// Default 20 (tuned on Hamlyn rectified01 and the synthetic surface: 7 left the smooth
    /// tissue noisy, so the left-right check threw a third of it away).
    pub p1: u16,
    /// Penalty for a larger disparity jump; must exceed `p1`. Default 200.
    pub p2: u16,
    /// When > 0, P2 shrinks across intensity edges: `max(p1, p2 / (1 + |dI| / scale))`, so
    /// depth discontinuities, which tend to sit on edges, are cheaper. 0 = constant P2.
    /// Default 0 (on tissue the edges are mostly texture, not depth edges).
    pub p2_gradient_scale: f32,
    /// A match is kept when every disparity more than 1 px from the best costs at least
    /// `best * (1 + uniqueness)`. 0 disables the test. Default 0.02.
    pub uniqueness: f32,
    /// Largest left-right disagreement, pixels; negative disables the check. Default 1.
    pub lr_max_diff: f32,
    /// Connected disparity regions of at most this many pixels are removed; 0 disables the
    /// speckle filter. Default 150.
    pub speckle_max_size: u32,
    /// Neighbours differing by at most this many pixels of disparity belong to one region.
    /// Default 1.
    pub speckle_range: f32,
    /// A 3 x 3 median filter over the valid disparities, last (each valid pixel takes the
    /// median of the valid pixels around it; invalid pixels stay invalid): Hirschmüller's SGM
    /// post-filter, it removes the pixel-scale noise of the census costs. Default true.
    pub median: bool,
    /// How many times the 3 x 3 median runs with `median` (1-4), each on the last one's
    /// output: repeated, it smooths over a wider window (what the census costs' pixel-scale
    /// noise needs) at about 0.5 ms a pass on 640x480. Default 3, chosen on Hamlyn frames
    /// 0-540 step 60: abs_rel 0.0273 against 0.0278 with one pass (depth scored in float);
    /// held out (frames 30-570 step 60) 0.0291 against 0.0295, and on the synthetic surface
    /// (exact depth) 0.0130 against 0.0138.
    pub median_passes: u32,
    /// With five paths, first match a 4x-reduced pair over the whole range, then search only
    /// what its valid matches found: with `band` > 0 a band of disparities per pixel, else
    /// the span of the whole frame's (1st to 99th percentile, widened by `AUTO_RANGE_MARGIN`
    /// px, rounded up to 8 disparities: on Hamlyn 64 become about 32). Falls back to the
    /// whole range when the reduced pair gives too few matches. Default true.
    pub auto_range: bool,
    /// With `auto_range`, search each pixel over its own band of this many disparities rather
    /// than one span for the whole frame: the band is centred on the range of the reduced
    /// pair's valid matches in the 3 x 3 reduced pixels around it (tSGM's coarse-to-fine
    /// range). 0 = one span per frame; otherwise 8, 16, 24 or 32 (fewer than
    /// `num_disparities`, else the span is used). Reduced pixels with no valid match around
    /// them take the range of the nearest ones that have. A best match on a band's edge is
    /// rejected (out of range), so a band the reduced match got wrong loses pixels rather
    /// than giving wrong depth. Default 8: on Hamlyn (frames 0-540 step 60) abs_rel 0.0275 at
    /// 98.6 % coverage in 0.25-0.27x the time of OpenCV's 8-path SGBM, against 0.0275 at
    /// 98.9 % in 0.26-0.27x with 16 and 0.0274 at 98.6 % in 0.43x with one span per frame.
    pub band: u32,
    /// Mask the black border of rectified frames (both views) so that no depth comes from it.
    /// Default true.
    pub mask_border: bool,
    /// Black-border detection parameters.
    pub border: BlackBorderParams,
}

impl Default for StereoConfig {
    fn default() -> Self {
        Self {
            min_disparity: 0,
            num_disparities: 64,
            census_width: 9,
            census_height: 7,
            census_sparse: true,
            gradient_weight: 2,
            paths: StereoPaths::Five,
            p1: 20,
            p2: 200,
            p2_gradient_scale: 0.0,
            uniqueness: 0.02,
            lr_max_diff: 1.0,
            speckle_max_size: 150,
            speckle_range: 1.0,
            median: true,
            median_passes: 3,
            auto_range: true,
            band: 8,
            mask_border: true,
            border: BlackBorderParams::default(),
        }
    }
}

/// The allowed [`StereoConfig::band`] widths (each one compiled kernel; 0 = off).
const BANDS: [u32; 5] = [0, 8, 16, 24, 32];

/// Padding value of the aggregation rows (outside the disparity range): large enough never to
/// win a minimum, small enough that adding a penalty cannot overflow `i16`.
const PAD: i16 = 8192;

impl StereoConfig {
    /// Census bits per pixel: the window less its centre, or with `census_sparse` its
    /// checkerboard half (the offsets `(dx, dy)` with `dx + dy` odd).
    pub fn census_bits(&self) -> u32 {
        let n = self.census_width * self.census_height;
        if self.census_sparse {
            // The corners are `rx + ry` steps from the centre: odd, the larger half is odd.
            if (self.census_width / 2 + self.census_height / 2) % 2 == 1 {
                n.div_ceil(2)
            } else {
                n / 2
            }
        } else {
            n - 1
        }
    }

    /// The largest matching cost: census bits plus the gradient term's.
    pub fn max_cost(&self) -> u32 {
        self.census_bits() + 16 * u32::from(self.gradient_weight)
    }

    /// Checks every field; the error names the first bad one.
    pub fn validate(&self) -> Result<(), StereoError> {
        fn bad<T: std::fmt::Display>(
            field: &'static str,
            value: T,
            expected: &'static str,
        ) -> Result<(), StereoError> {
            Err(StereoError::Config {
                field,
                value: value.to_string(),
                expected,
            })
        }
        if !(2..=256).contains(&self.num_disparities) {
            return bad("num_disparities", self.num_disparities, "2 to 256");
        }
        if self.min_disparity > 4096 {
            return bad("min_disparity", self.min_disparity, "0 to 4096");
        }
        for (field, v) in [
            ("census_width", self.census_width),
            ("census_height", self.census_height),
        ] {
            if !(3..=9).contains(&v) || v % 2 == 0 {
                return bad(field, v, "an odd number from 3 to 9");
            }
        }
        if self.census_sparse && self.census_bits() > 32 {
            return bad(
                "census_height",
                self.census_height,
                "a sparse census of at most 32 bits (9x7, 7x9 or smaller)",
            );
        }
        if self.census_width * self.census_height > 65 {
            return bad(
                "census_height",
                self.census_height,
                "census_width x census_height - 1 <= 64 bits",
            );
        }
        if self.gradient_weight > 3 {
            return bad("gradient_weight", self.gradient_weight, "0 to 3");
        }
        if self.p1 == 0 || self.p1 > 1000 {
            return bad("p1", self.p1, "1 to 1000");
        }
        // 8 paths x (max cost 64 + 3 x 16 + p2) must stay below PAD and i16::MAX.
        if self.p2 <= self.p1 || self.p2 > 900 {
            return bad("p2", self.p2, "greater than p1 and at most 900");
        }
        if !(self.p2_gradient_scale.is_finite() && self.p2_gradient_scale >= 0.0) {
            return bad(
                "p2_gradient_scale",
                self.p2_gradient_scale,
                "a finite number >= 0",
            );
        }
        if !(self.uniqueness.is_finite() && (0.0..1.0).contains(&self.uniqueness)) {
            return bad("uniqueness", self.uniqueness, "0 <= uniqueness < 1");
        }
        if !self.lr_max_diff.is_finite() {
            return bad("lr_max_diff", self.lr_max_diff, "a finite number");
        }
        if !(self.speckle_range.is_finite() && self.speckle_range >= 0.0) {
            return bad("speckle_range", self.speckle_range, "a finite number >= 0");
        }
        if !(1..=4).contains(&self.median_passes) {
            return bad("median_passes", self.median_passes, "1 to 4");
        }
        if !BANDS.contains(&self.band) {
            return bad("band", self.band, "0, 8, 16, 24 or 32");
        }
        Ok(())
    }
}

/// What [`StereoMatcher::compute`] writes.
#[derive(Debug, Clone, PartialEq)]
pub struct StereoOutput {
    /// Depth of the left view, metres, NaN invalid.
    pub depth: DepthImage,
    /// Sub-pixel disparity of the left view, pixels, NaN invalid.
    pub disparity: Image<f32>,
    /// Cost margin of each valid match, `(second_best - best) / second_best` in `[0, 1]` over
    /// disparities more than 1 px from the best; 0 where invalid.
    pub confidence: Image<f32>,
}

impl Default for StereoOutput {
    fn default() -> Self {
        Self {
            depth: Image::new(0, 0, f32::NAN),
            disparity: Image::new(0, 0, f32::NAN),
            confidence: Image::new(0, 0, 0.0),
        }
    }
}

/// Why pixels were rejected, counted over one frame.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct StereoStats {
    /// Pixels with a depth.
    pub valid: usize,
    /// In the black border of the left view, or matched into the right view's border.
    pub border: usize,
    /// Disparity range falls off the image (left columns), or the best disparity is at the
    /// range's edge where no parabola fits.
    pub out_of_range: usize,
    /// Failed the uniqueness test.
    pub ambiguous: usize,
    /// Failed the left-right check.
    pub lr_inconsistent: usize,
    /// Removed by the speckle filter.
    pub speckle: usize,
}

/// Per-pixel verdict before the speckle filter.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Verdict {
    Valid,
    Border,
    OutOfRange,
    Ambiguous,
}

/// A reusable semi-global matcher: holds the config and every per-frame buffer.
#[derive(Debug, Clone)]
pub struct StereoMatcher {
    config: StereoConfig,
    width: usize,
    height: usize,
    grey_l: Vec<u8>,
    grey_r: Vec<u8>,
    padded: Vec<u8>,
    census_l: Vec<u64>,
    census_r: Vec<u64>,
    codes32_l: Vec<u32>,
    codes32_r: Vec<u32>,
    grad_l: Vec<u8>,
    grad_r: Vec<u8>,
    cost: Vec<u8>,
    sum_fwd: Vec<i16>,
    sum_bwd: Vec<i16>,
    sweep_fwd: SweepBuffers,
    sweep_bwd: SweepBuffers,
    bands: Vec<BandBuffers>,
    right_best: Vec<u16>,
    right_cost: Vec<i32>,
    verdict: Vec<Verdict>,
    border_l: Mask,
    border_r: Mask,
    labels: Vec<u32>,
    region: Vec<u32>,
    queue: Vec<u32>,
    median_buf: Vec<f32>,
    /// First disparity of each pixel's searched run (`num_disparities` long while matching):
    /// one value for the whole frame, or per pixel with [`StereoConfig::band`].
    offsets: Vec<u16>,
    coarse: Option<Box<Coarse>>,
}

/// The reduced pair and matcher of [`StereoConfig::auto_range`].
#[derive(Debug, Clone)]
struct Coarse {
    matcher: StereoMatcher,
    left: Image<u8>,
    right: Image<u8>,
    out: StereoOutput,
    hist: Vec<u32>,
    /// Per reduced pixel, the lowest and highest full-resolution disparity of the valid
    /// reduced matches around it (`u16::MAX` / 0 where none), and the previous fill pass.
    lo: Vec<u16>,
    hi: Vec<u16>,
    lo_prev: Vec<u16>,
    hi_prev: Vec<u16>,
}

/// Row buffers of one sweep: previous and current rows of each direction, padded per pixel.
#[derive(Debug, Clone, Default)]
struct SweepBuffers {
    prev: Vec<Vec<i16>>,
    cur: Vec<Vec<i16>>,
    prev_min: Vec<Vec<i16>>,
    cur_min: Vec<Vec<i16>>,
    horiz: [Vec<i16>; 2],
    init: Vec<i16>,
}

impl StereoMatcher {
    /// A matcher with `config` (validated).
    pub fn new(config: StereoConfig) -> Result<Self, StereoError> {
        config.validate()?;
        Ok(Self {
            config,
            width: 0,
            height: 0,
            grey_l: Vec::new(),
            grey_r: Vec::new(),
            padded: Vec::new(),
            census_l: Vec::new(),
            census_r: Vec::new(),
            codes32_l: Vec::new(),
            codes32_r: Vec::new(),
            grad_l: Vec::new(),
            grad_r: Vec::new(),
            cost: Vec::new(),
            sum_fwd: Vec::new(),
            sum_bwd: Vec::new(),
            sweep_fwd: SweepBuffers::default(),
            sweep_bwd: SweepBuffers::default(),
            bands: Vec::new(),
            right_best: Vec::new(),
            right_cost: Vec::new(),
            verdict: Vec::new(),
            border_l: Image::new(0, 0, false),
            border_r: Image::new(0, 0, false),
            labels: Vec::new(),
            region: Vec::new(),
            queue: Vec::new(),
            median_buf: Vec::new(),
            offsets: Vec::new(),
            coarse: None,
        })
    }

    /// The configuration.
    pub fn config(&self) -> &StereoConfig {
        &self.config
    }

    /// Matches a rectified colour pair: depth of the left view from focal length `fx`
    /// (pixels) and `baseline_m` (metres). `out` is resized to the image.
    pub fn compute(
        &mut self,
        left: &Rgb8Image,
        right: &Rgb8Image,
        fx: f64,
        baseline_m: f64,
        out: &mut StereoOutput,
    ) -> Result<StereoStats, StereoError> {
        check_pair(left.size(), right.size())?;
        self.resize(left.width(), left.height(), fx, baseline_m)?;
        to_grey(left, &mut self.grey_l);
        to_grey(right, &mut self.grey_r);
        if self.config.mask_border {
            black_border_mask(left, &self.config.border, &mut self.border_l);
            black_border_mask(right, &self.config.border, &mut self.border_r);
        } else {
            self.border_l.reset(left.width(), left.height(), false);
            self.border_r.reset(left.width(), left.height(), false);
        }
        Ok(self.run(fx, baseline_m, out))
    }

    /// Matches a rectified grey pair (`u8` levels); no border masking.
    pub fn compute_grey(
        &mut self,
        left: &Image<u8>,
        right: &Image<u8>,
        fx: f64,
        baseline_m: f64,
        out: &mut StereoOutput,
    ) -> Result<StereoStats, StereoError> {
        check_pair(left.size(), right.size())?;
        self.resize(left.width(), left.height(), fx, baseline_m)?;
        self.grey_l.clear();
        self.grey_l.extend_from_slice(left.data());
        self.grey_r.clear();
        self.grey_r.extend_from_slice(right.data());
        self.border_l.reset(left.width(), left.height(), false);
        self.border_r.reset(left.width(), left.height(), false);
        Ok(self.run(fx, baseline_m, out))
    }

    fn resize(
        &mut self,
        width: u32,
        height: u32,
        fx: f64,
        baseline_m: f64,
    ) -> Result<(), StereoError> {
        for (field, value) in [("fx", fx), ("baseline_m", baseline_m)] {
            if !(value.is_finite() && value > 0.0) {
                return Err(StereoError::Geometry { field, value });
            }
        }
        let c = &self.config;
        let need_w = c.min_disparity + c.num_disparities + c.census_width;
        if width < need_w || height < c.census_height {
            return Err(StereoError::TooSmall {
                width,
                height,
                expected: format!(
                    "at least {need_w} columns (min_disparity + num_disparities + census_width) and {} rows",
                    c.census_height
                ),
            });
        }
        let (w, h, d) = (width as usize, height as usize, c.num_disparities as usize);
        self.width = w;
        self.height = h;
        let n = w * h;
        // resize() keeps the allocation when the size repeats; contents are overwritten.
        if c.paths != StereoPaths::Five {
            self.cost.resize(n * d, 0);
            self.sum_fwd.resize(n * d, 0);
            self.sum_bwd.resize(n * d, 0);
        }
        self.right_best.resize(n, 0);
        self.right_cost.resize(n, 0);
        self.verdict.resize(n, Verdict::Valid);
        self.labels.resize(n, 0);
        self.offsets.resize(n, 0);
        let dirs = match c.paths {
            StereoPaths::Four => 1,
            StereoPaths::Eight => 3,
            // Five keeps its row buffers per band (`BandBuffers`).
            StereoPaths::Five => 0,
        };
        for s in [&mut self.sweep_fwd, &mut self.sweep_bwd] {
            for rows in [&mut s.prev, &mut s.cur] {
                rows.resize(dirs, Vec::new());
                for r in rows.iter_mut() {
                    r.resize(w * (d + 2), 0);
                }
            }
            for mins in [&mut s.prev_min, &mut s.cur_min] {
                mins.resize(dirs, Vec::new());
                for r in mins.iter_mut() {
                    r.resize(w, 0);
                }
            }
            for hb in &mut s.horiz {
                hb.resize(d + 2, 0);
            }
            s.init.clear();
            s.init.resize(d + 2, 0);
            s.init[0] = PAD;
            s.init[d + 1] = PAD;
        }
        Ok(())
    }

    fn run(&mut self, fx: f64, baseline_m: f64, out: &mut StereoOutput) -> StereoStats {
        let c = &self.config;
        let whole = (c.min_disparity, c.num_disparities);
        let (mut range, mut band) = (whole, 0);
        if c.auto_range && c.paths == StereoPaths::Five && self.coarse_match() {
            let k = self.config.band;
            if k > 0 && k < whole.1 && self.coarse_bands(k) {
                band = k;
                range.1 = k;
            } else if let Some(span) = self.coarse_span() {
                range = span;
            }
        }
        if band == 0 {
            self.offsets.fill(range.0 as u16);
        }
        (self.config.min_disparity, self.config.num_disparities) = range;
        let stats = self.run_range(fx, baseline_m, band as usize, out);
        (self.config.min_disparity, self.config.num_disparities) = whole;
        stats
    }

    /// The disparity range `(min_disparity, num_disparities)` that the valid matches of the
    /// 4x-reduced pair span (see [`StereoConfig::auto_range`]), or `None` (whole range).
    #[cfg(test)]
    fn coarse_range(&mut self) -> Option<(u32, u32)> {
        if self.coarse_match() {
            self.coarse_span()
        } else {
            None
        }
    }

    /// Matches the 4x-reduced pair over the whole range into `self.coarse`; false when the
    /// image is too small for it or it gives too few valid matches (then the whole range is
    /// searched).
    fn coarse_match(&mut self) -> bool {
        let c = &self.config;
        let (w, h) = (self.width, self.height);
        let (cw, chh) = (w / COARSE, h / COARSE);
        let (min_d, nd) = (c.min_disparity, c.num_disparities);
        let cfg = StereoConfig {
            min_disparity: min_d / COARSE as u32,
            num_disparities: nd.div_ceil(COARSE as u32).max(4),
            auto_range: false,
            median: false,
            speckle_max_size: 10,
            mask_border: false,
            ..c.clone()
        };
        if (cw as u32) < cfg.min_disparity + cfg.num_disparities + cfg.census_width + 8
            || (chh as u32) < 2 * cfg.census_height
            || nd <= 16
        {
            return false;
        }
        let coarse = match &mut self.coarse {
            Some(k) if k.matcher.config == cfg => k,
            slot => {
                let Ok(matcher) = StereoMatcher::new(cfg) else {
                    return false;
                };
                slot.insert(Box::new(Coarse {
                    matcher,
                    left: Image::new(0, 0, 0),
                    right: Image::new(0, 0, 0),
                    out: StereoOutput::default(),
                    hist: Vec::new(),
                    lo: Vec::new(),
                    hi: Vec::new(),
                    lo_prev: Vec::new(),
                    hi_prev: Vec::new(),
                }))
            }
        };
        for (src, dst) in [
            (&self.grey_l, &mut coarse.left),
            (&self.grey_r, &mut coarse.right),
        ] {
            dst.reset(cw as u32, chh as u32, 0);
            box_reduce(src, w, COARSE, cw, chh, dst.data_mut());
        }
        if coarse
            .matcher
            .compute_grey(&coarse.left, &coarse.right, 1.0, 1.0, &mut coarse.out)
            .is_err()
        {
            return false;
        }
        // Valid matches outside the border, in place: the rest become NaN.
        let bl = self.border_l.data();
        let mut n = 0usize;
        let half = COARSE / 2;
        for (i, d) in coarse.out.disparity.data_mut().iter_mut().enumerate() {
            let (x, y) = (i % cw, i / cw);
            if bl[(y * COARSE + half) * w + x * COARSE + half] {
                *d = f32::NAN;
            }
            n += usize::from(d.is_finite());
        }
        n * 50 >= cw * chh
    }

    /// The span of [`StereoConfig::auto_range`] from the reduced matches of
    /// [`Self::coarse_match`]: `(min_disparity, num_disparities)`.
    fn coarse_span(&mut self) -> Option<(u32, u32)> {
        let c = &self.config;
        let (min_d, nd) = (c.min_disparity, c.num_disparities);
        let coarse = self.coarse.as_mut()?;
        // Histogram of the valid disparities in full-resolution pixels.
        let top = (min_d + nd) as usize;
        coarse.hist.clear();
        coarse.hist.resize(top + 1, 0);
        let mut n = 0u32;
        for &d in coarse.out.disparity.data() {
            if d.is_finite() {
                coarse.hist[((d * COARSE as f32).round() as usize).min(top)] += 1;
                n += 1;
            }
        }
        if n == 0 {
            return None;
        }
        let percentile = |q: u32| {
            let mut acc = 0;
            coarse.hist.iter().position(|&k| {
                acc += k;
                acc * 100 >= q * n
            })
        };
        let (lo, hi) = (percentile(1)? as u32, percentile(99)? as u32);
        let lo = lo.saturating_sub(AUTO_RANGE_MARGIN).max(min_d);
        let hi = (hi + AUTO_RANGE_MARGIN).min(min_d + nd);
        let span = (hi.saturating_sub(lo)).next_multiple_of(8).clamp(16, nd);
        let lo = lo.min(min_d + nd - span);
        Some((lo, span))
    }

    /// Per-pixel bands of `k` disparities (see [`StereoConfig::band`]) from the reduced
    /// matches of [`Self::coarse_match`], into `self.offsets`; false when there are none.
    fn coarse_bands(&mut self, k: u32) -> bool {
        let c = &self.config;
        let (min_d, nd) = (c.min_disparity, c.num_disparities);
        let (w, h) = (self.width, self.height);
        let Some(coarse) = self.coarse.as_mut() else {
            return false;
        };
        let Coarse {
            lo,
            hi,
            lo_prev,
            hi_prev,
            out,
            left,
            ..
        } = &mut **coarse;
        let (cw, ch) = (left.width() as usize, left.height() as usize);
        let disp = out.disparity.data();
        lo.clear();
        lo.resize(cw * ch, u16::MAX);
        hi.clear();
        hi.resize(cw * ch, 0);
        // The range of the valid matches in each 3 x 3 window, full-resolution pixels.
        for cy in 0..ch {
            for cx in 0..cw {
                let (mut l, mut u) = (f32::INFINITY, f32::NEG_INFINITY);
                for yy in cy.saturating_sub(1)..(cy + 2).min(ch) {
                    for &d in &disp[yy * cw + cx.saturating_sub(1)..yy * cw + (cx + 2).min(cw)] {
                        if d.is_finite() {
                            l = l.min(d);
                            u = u.max(d);
                        }
                    }
                }
                if l.is_finite() {
                    let f = COARSE as f32;
                    lo[cy * cw + cx] = (l * f).floor() as u16;
                    hi[cy * cw + cx] = (u * f).ceil() as u16;
                }
            }
        }
        // Windows with no valid match take the union of their known 4-neighbours' ranges,
        // a ring per pass.
        for _ in 0..BAND_FILL_PASSES {
            lo_prev.clone_from(lo);
            hi_prev.clone_from(hi);
            let mut unknown = false;
            for i in 0..cw * ch {
                if lo_prev[i] != u16::MAX {
                    continue;
                }
                let (x, y) = (i % cw, i / cw);
                for (ok, j) in [
                    (x > 0, i.wrapping_sub(1)),
                    (x + 1 < cw, i + 1),
                    (y > 0, i.wrapping_sub(cw)),
                    (y + 1 < ch, i + cw),
                ] {
                    if ok && lo_prev[j] != u16::MAX {
                        lo[i] = lo[i].min(lo_prev[j]);
                        hi[i] = hi[i].max(hi_prev[j]);
                    }
                }
                unknown |= lo[i] == u16::MAX;
            }
            if !unknown {
                break;
            }
        }
        let Some(span) = self.coarse_span() else {
            return false;
        };
        let Some(coarse) = self.coarse.as_mut() else {
            return false;
        };
        let (cw, ch) = (coarse.left.width() as usize, coarse.left.height() as usize);
        // The band start of each reduced pixel, centred on its range, inside the whole range
        // (into `lo_prev`, free now), then spread over its 4 x 4 pixels.
        let (first, last) = (min_d, min_d + nd - k);
        let Coarse {
            lo, hi, lo_prev, ..
        } = &mut **coarse;
        for ((start, &l), &u) in lo_prev.iter_mut().zip(lo.iter()).zip(hi.iter()) {
            let (l, u) = if l == u16::MAX {
                (span.0, span.0 + span.1)
            } else {
                (u32::from(l), u32::from(u))
            };
            *start = (l + u).div_ceil(2).saturating_sub(k / 2).clamp(first, last) as u16;
        }
        for (y, row) in self.offsets.chunks_exact_mut(w).enumerate().take(h) {
            let starts = &lo_prev[(y / COARSE).min(ch - 1) * cw..][..cw];
            let (body, tail) = row.split_at_mut(cw * COARSE);
            for (o, &b) in body.chunks_exact_mut(COARSE).zip(starts) {
                o.fill(b);
            }
            tail.fill(starts[cw - 1]);
        }
        true
    }

    /// Matching over `self.offsets` (each pixel's first disparity) and `num_disparities`;
    /// `band` > 0 when the offsets differ per pixel ([`StereoConfig::band`]).
    fn run_range(
        &mut self,
        fx: f64,
        baseline_m: f64,
        band: usize,
        out: &mut StereoOutput,
    ) -> StereoStats {
        let (w, h) = (self.width, self.height);
        let c = self.config.clone();
        let nd = c.num_disparities as usize;
        let params = SweepParams {
            width: w,
            height: h,
            nd,
            eight: c.paths == StereoPaths::Eight,
            p1: c.p1 as i16,
            p2: c.p2 as i16,
            p2_scale: c.p2_gradient_scale,
            band,
        };
        out.depth.reset(w as u32, h as u32, f32::NAN);
        out.disparity.reset(w as u32, h as u32, f32::NAN);
        out.confidence.reset(w as u32, h as u32, 0.0);
        // The code buffers are taken out and put back so that `match_codes` can borrow the
        // rest of the matcher (no allocation: the vectors move).
        if c.census_sparse {
            let (mut cl, mut cr) = (
                std::mem::take(&mut self.codes32_l),
                std::mem::take(&mut self.codes32_r),
            );
            self.match_codes(&mut cl, &mut cr, &params, out);
            (self.codes32_l, self.codes32_r) = (cl, cr);
        } else {
            let (mut cl, mut cr) = (
                std::mem::take(&mut self.census_l),
                std::mem::take(&mut self.census_r),
            );
            self.match_codes(&mut cl, &mut cr, &params, out);
            (self.census_l, self.census_r) = (cl, cr);
        }
        let mut stats = StereoStats::default();
        self.lr_check(out, &mut stats);
        if c.speckle_max_size > 0 {
            stats.speckle = speckle_filter(
                out.disparity.data_mut(),
                w,
                h,
                c.speckle_max_size as usize,
                c.speckle_range,
                &mut self.labels,
                &mut self.region,
                &mut self.queue,
            );
        }
        if c.median {
            for _ in 0..c.median_passes {
                median3_filter(out.disparity.data_mut(), w, &mut self.median_buf);
            }
        }
        let fb = (fx * baseline_m) as f32;
        for ((z, &disp), conf) in out
            .depth
            .data_mut()
            .iter_mut()
            .zip(out.disparity.data())
            .zip(out.confidence.data_mut())
        {
            if disp.is_finite() && disp > 0.0 {
                *z = fb / disp;
                stats.valid += 1;
            } else {
                *z = f32::NAN;
                *conf = 0.0;
            }
        }
        stats
    }

    /// Census of both views into `cl` and `cr` (the right one stored right to left per row),
    /// then aggregation and winner-take-all into `out` and the per-pixel verdicts.
    fn match_codes<T: Code>(
        &mut self,
        cl: &mut Vec<T>,
        cr: &mut Vec<T>,
        params: &SweepParams,
        out: &mut StereoOutput,
    ) {
        let (w, h, nd) = (self.width, self.height, params.nd);
        let c = &self.config;
        let window = (
            c.census_width as usize,
            c.census_height as usize,
            c.census_sparse,
        );
        cl.resize(w * h, T::default());
        cr.resize(w * h, T::default());
        census(&self.grey_l, w, h, window, false, &mut self.padded, cl);
        census(&self.grey_r, w, h, window, true, &mut self.padded, cr);
        let (mut gl, mut gr) = (
            std::mem::take(&mut self.grad_l),
            std::mem::take(&mut self.grad_r),
        );
        sobel_x(&self.grey_l, w, h, false, &mut gl);
        sobel_x(&self.grey_r, w, h, true, &mut gr);
        let (codes_l, codes_r) = (
            Codes {
                census: &cl[..],
                grad: &gl,
            },
            Codes {
                census: &cr[..],
                grad: &gr,
            },
        );
        let cost = CostParams {
            nd,
            weight: c.gradient_weight,
            max_cost: c.max_cost() as u8,
        };
        if c.paths == StereoPaths::Five {
            self.run_five(codes_l, codes_r, &cost, params, out);
        } else {
            matching_cost(codes_l, codes_r, w, &self.offsets, &cost, &mut self.cost);
            self.aggregate_two_sweeps(params, out);
        }
        (self.grad_l, self.grad_r) = (gl, gr);
    }

    /// [`StereoPaths::Four`] and [`StereoPaths::Eight`]: the two sweeps over the stored cost
    /// volume, then the winner-take-all over their sums.
    fn aggregate_two_sweeps(&mut self, params: &SweepParams, out: &mut StereoOutput) {
        let (cost, grey) = (&self.cost, &self.grey_l);
        let (sf, sb) = (&mut self.sum_fwd, &mut self.sum_bwd);
        let (bf, bb) = (&mut self.sweep_fwd, &mut self.sweep_bwd);
        rayon::join(
            || sweep::<false>(cost, grey, params, bf, sf),
            || sweep::<true>(cost, grey, params, bb, sb),
        );
        self.winner_take_all(out);
    }

    /// Best disparity per left pixel (sub-pixel, with the uniqueness test) and, per right
    /// pixel, the disparity of its cheapest unique claimant, row-parallel.
    fn winner_take_all(&mut self, out: &mut StereoOutput) {
        let (w, nd) = (self.width, self.config.num_disparities as usize);
        let min_d = self.config.min_disparity as usize;
        let sel = Selector::new(&self.config);
        let (sf, sb) = (&self.sum_fwd, &self.sum_bwd);
        let (bl, br) = (self.border_l.data(), self.border_r.data());
        out.disparity
            .data_mut()
            .par_chunks_mut(w)
            .zip(out.confidence.data_mut().par_chunks_mut(w))
            .zip(self.right_best.par_chunks_mut(w))
            .zip(self.right_cost.par_chunks_mut(w))
            .zip(self.verdict.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, ((((disp, conf), rbest), rkey), verdict))| {
                let mut total = [0i16; 256];
                rkey.fill(i32::MAX);
                let (bl, br) = (&bl[y * w..][..w], &br[y * w..][..w]);
                for x in 0..w {
                    let base = (y * w + x) * nd;
                    let t = &mut total[..nd];
                    for ((t, &a), &b) in t
                        .iter_mut()
                        .zip(&sf[base..base + nd])
                        .zip(&sb[base..base + nd])
                    {
                        *t = a + b;
                    }
                    let best_c = t.iter().copied().fold(i16::MAX, i16::min);
                    let (v, d, c) = sel.select(t, best_c, x, min_d, bl[x], br, rkey);
                    verdict[x] = v;
                    disp[x] = d;
                    conf[x] = c;
                }
                finish_claims(rkey, rbest);
            });
    }

    /// [`StereoPaths::Five`]: census, then one top-to-bottom pass per row band that computes a
    /// row's costs, its four forward paths (left-to-right and the three from the row above),
    /// then runs the right-to-left path with the winner-take-all fused in. Bands after the
    /// first start `BAND_WARMUP` rows early so that their downward paths have history.
    fn run_five<T: Code>(
        &mut self,
        cl: Codes<'_, T>,
        cr: Codes<'_, T>,
        cost: &CostParams,
        params: &SweepParams,
        out: &mut StereoOutput,
    ) {
        let (w, h) = (self.width, self.height);
        let c = &self.config;
        let bands = rayon::current_num_threads().clamp(1, (h / (4 * BAND_WARMUP)).max(1));
        let rows = h.div_ceil(bands);
        self.bands.resize_with(bands, BandBuffers::default);
        let sel = Selector::new(c);
        let ctx = FiveContext {
            cl,
            cr,
            cost,
            grey: &self.grey_l,
            bl: self.border_l.data(),
            br: self.border_r.data(),
            p: params,
            sel,
            offsets: &self.offsets,
        };
        // P2 and the run length as constants where they can be.
        let band_fn = match (params.p2_scale > 0.0, params.nd) {
            (true, _) => five_band::<T, true, 0>,
            (false, 8) => five_band::<T, false, 8>,
            (false, 16) => five_band::<T, false, 16>,
            (false, 24) => five_band::<T, false, 24>,
            (false, 32) => five_band::<T, false, 32>,
            (false, _) => five_band::<T, false, 0>,
        };
        out.disparity
            .data_mut()
            .par_chunks_mut(rows * w)
            .zip(out.confidence.data_mut().par_chunks_mut(rows * w))
            .zip(self.right_best.par_chunks_mut(rows * w))
            .zip(self.verdict.par_chunks_mut(rows * w))
            .zip(self.bands.par_iter_mut())
            .enumerate()
            .for_each(|(b, ((((disp, conf), rbest), verdict), buf))| {
                let y0 = b * rows;
                let y1 = (y0 + rows).min(h);
                band_fn(&ctx, y0, y1, buf, disp, conf, rbest, verdict);
            });
    }

    fn lr_check(&self, out: &mut StereoOutput, stats: &mut StereoStats) {
        let w = self.width;
        let max_diff = self.config.lr_max_diff;
        // The verdict counts as three counting passes (vector compares): one counter bumped
        // per pixel in the loop below was a store-to-load chain.
        let count = |k: Verdict| self.verdict.iter().filter(|&&v| v == k).count();
        stats.border += count(Verdict::Border);
        stats.out_of_range += count(Verdict::OutOfRange);
        stats.ambiguous += count(Verdict::Ambiguous);
        if max_diff < 0.0 {
            return;
        }
        let disp = out.disparity.data_mut();
        let mut failed = 0;
        for ((disp, verdict), rbest) in disp
            .chunks_exact_mut(w)
            .zip(self.verdict.chunks_exact(w))
            .zip(self.right_best.chunks_exact(w))
        {
            for (x, (d, &v)) in disp.iter_mut().zip(verdict).enumerate() {
                if v != Verdict::Valid {
                    continue;
                }
                // Both integer neighbours of the sub-pixel disparity must disagree with the
                // right pixel's claimant; unclaimed right pixels pass. A valid disparity is at
                // least 0.5 (the best index is at least 1), so the cast floors it (`floorf` is
                // a library call on SSE2).
                // (`i32`: conversions between `f32` and 64-bit integers take several
                // instructions on x86-64.)
                let lo = *d as i32;
                let hi = lo + i32::from(*d > lo as f32);
                let agrees = |di: i32| {
                    let xr = x as i32 - di;
                    xr < 0 || {
                        let rb = rbest[xr as usize];
                        rb == u16::MAX || ((i32::from(rb) - di) as f32).abs() <= max_diff
                    }
                };
                if !(agrees(lo) || agrees(hi)) {
                    *d = f32::NAN;
                    failed += 1;
                }
            }
        }
        stats.lr_inconsistent += failed;
    }
}

fn check_pair(l: (u32, u32), r: (u32, u32)) -> Result<(), StereoError> {
    if l != r {
        return Err(StereoError::SizeMismatch {
            left_width: l.0,
            left_height: l.1,
            right_width: r.0,
            right_height: r.1,
        });
    }
    Ok(())
}

/// Grey level with the weights of [`crate::image::grey_from_rgb`], as `u8`.
fn to_grey(src: &Rgb8Image, dst: &mut Vec<u8>) {
    dst.clear();
    dst.extend(src.data().iter().map(|p| {
        ((p[0] as u32 * 4899 + p[1] as u32 * 9617 + p[2] as u32 * 1868 + 8192) >> 14) as u8
    }));
}

/// Census transform with edge replication: bit set where the neighbour is darker than the
/// centre (centre skipped). The bits are built a byte at a time over runs of `CENSUS_RUN`
/// pixels (neighbours `8b..8b+8` in raster order make byte `b`), so the comparisons run on
/// 16 `u8` lanes; the bytes are then packed into one `u64` per pixel. With `reverse` each
/// output row is stored right to left (what [`cost_row`] reads for the right view).
#[allow(clippy::too_many_arguments)]
fn census<T: Code>(
    src: &[u8],
    w: usize,
    h: usize,
    (cw, ch, sparse): (usize, usize, bool),
    reverse: bool,
    padded: &mut Vec<u8>,
    dst: &mut [T],
) {
    const CENSUS_RUN: usize = 64;
    let (rx, ry) = (cw / 2, ch / 2);
    let pw = w + 2 * rx;
    padded.clear();
    for py in 0..h + 2 * ry {
        let row = &src[py.saturating_sub(ry).min(h - 1) * w..][..w];
        padded.extend(std::iter::repeat_n(row[0], rx));
        padded.extend_from_slice(row);
        padded.extend(std::iter::repeat_n(row[w - 1], rx));
    }
    let padded = &padded[..];
    let mut offsets = [(0usize, 0usize); 64];
    let mut n_off = 0;
    for dy in 0..ch {
        for dx in 0..cw {
            if (dy, dx) != (ry, rx) && (!sparse || (dx + dy + rx + ry) % 2 == 1) {
                offsets[n_off] = (dy, dx);
                n_off += 1;
            }
        }
    }
    let offsets = &offsets[..n_off];
    dst.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        for (x0, o) in (0..w).step_by(CENSUS_RUN).zip(out.chunks_mut(CENSUS_RUN)) {
            let n = o.len();
            let centre = &padded[(y + ry) * pw + rx + x0..][..n];
            let mut planes = [[0u8; CENSUS_RUN]; 8];
            for (plane, offs) in planes.iter_mut().zip(offsets.chunks(8)) {
                let plane = &mut plane[..n];
                for (bit, &(dy, dx)) in offs.iter().enumerate() {
                    let nb = &padded[(y + dy) * pw + dx + x0..][..n];
                    let b = 1u8 << bit;
                    for ((p, &v), &c) in plane.iter_mut().zip(nb).zip(centre) {
                        *p |= b & 0u8.wrapping_sub(u8::from(v < c));
                    }
                }
            }
            for (l, o) in o.iter_mut().enumerate() {
                *o = T::from_bytes(std::array::from_fn(|b| planes[b][l]));
            }
        }
        if reverse {
            out.reverse();
        }
    });
}

/// Widening of the reduced pair's disparity span on each side, full-resolution pixels.
const AUTO_RANGE_MARGIN: u32 = 6;

/// The reduction of [`StereoConfig::auto_range`]'s coarse pair.
const COARSE: usize = 4;

/// Rings of reduced pixels that [`StereoMatcher::coarse_bands`] fills into a hole of the
/// reduced matches; pixels farther in take the frame's span.
const BAND_FILL_PASSES: usize = 8;

/// `f` x `f` box means of `src` (rows of `w`) into `dst` (`cw` x `ch`).
fn box_reduce(src: &[u8], w: usize, f: usize, cw: usize, ch: usize, dst: &mut [u8]) {
    let area = (f * f) as u32;
    for (y, row) in dst.chunks_exact_mut(cw).enumerate().take(ch) {
        for (x, o) in row.iter_mut().enumerate() {
            let mut sum = 0u32;
            for yy in y * f..(y + 1) * f {
                for &v in &src[yy * w + x * f..][..f] {
                    sum += u32::from(v);
                }
            }
            *o = ((sum + area / 2) / area) as u8;
        }
    }
}

/// One view's census codes and horizontal gradients (rows of the image width).
#[derive(Debug, Clone, Copy)]
struct Codes<'a, T> {
    census: &'a [T],
    grad: &'a [u8],
}

impl<'a, T> Codes<'a, T> {
    fn row(&self, y: usize, w: usize) -> Codes<'a, T> {
        Codes {
            census: &self.census[y * w..][..w],
            grad: &self.grad[y * w..][..w],
        }
    }
}

/// What the matching cost needs besides the codes.
#[derive(Debug, Clone, Copy)]
struct CostParams {
    nd: usize,
    weight: u8,
    /// Cost of disparities whose right pixel falls off the image.
    max_cost: u8,
}

/// Matching cost per (pixel, disparity index): census Hamming distance plus the weighted,
/// capped gradient difference; disparities whose right pixel falls off the image get the
/// largest cost.
fn matching_cost<T: Code>(
    cl: Codes<'_, T>,
    cr: Codes<'_, T>,
    w: usize,
    offsets: &[u16],
    p: &CostParams,
    cost: &mut [u8],
) {
    cost.par_chunks_mut(w * p.nd)
        .enumerate()
        .for_each(|(y, row)| {
            cost_row::<T, u8, 0>(cl.row(y, w), cr.row(y, w), &offsets[y * w..][..w], p, row);
        });
}

/// [`matching_cost`] of one row: `l` is the left row, `r_rev` the right row stored right to
/// left, so that disparities `o, o + 1, ..` of left pixel `x` (`o = offsets[x]`) read
/// `r_rev` forwards from `w - 1 - x + o` (contiguous: the popcounts and differences
/// vectorise). `N` > 0 is `p.nd` as a constant.
fn cost_row<T: Code, K: Copy + From<u8> + std::ops::Add<Output = K>, const N: usize>(
    l: Codes<'_, T>,
    r_rev: Codes<'_, T>,
    offsets: &[u16],
    p: &CostParams,
    row: &mut [K],
) {
    // The weight as a constant, so that the multiply is adds on `u8` lanes (SSE2 has no
    // byte multiply).
    match p.weight {
        0 => cost_row_w::<0, T, K, N>(l, r_rev, offsets, p, row),
        1 => cost_row_w::<1, T, K, N>(l, r_rev, offsets, p, row),
        2 => cost_row_w::<2, T, K, N>(l, r_rev, offsets, p, row),
        _ => cost_row_w::<3, T, K, N>(l, r_rev, offsets, p, row),
    }
}

/// [`cost_row`] with gradient weight `W`: the Hamming distances, then the gradient term in a
/// second loop (one loop mixing `u32` popcounts and `u8` differences vectorised poorly).
#[inline(always)]
fn cost_row_w<
    const W: u8,
    T: Code,
    K: Copy + From<u8> + std::ops::Add<Output = K>,
    const N: usize,
>(
    l: Codes<'_, T>,
    r_rev: Codes<'_, T>,
    offsets: &[u16],
    p: &CostParams,
    row: &mut [K],
) {
    let w = l.census.len();
    let nd = if N > 0 { N } else { p.nd };
    for ((x, c), &o) in row.chunks_exact_mut(nd).enumerate().zip(offsets) {
        let o = usize::from(o);
        let valid = (x + 1).saturating_sub(o).min(nd);
        if N > 0 && valid == N {
            // The whole run as straight-line vector code: the distances and the gradient
            // term into arrays of their own, then one sum (summed in place on `K`, or with
            // `abs_diff`, part of it ran scalar).
            let start = w - 1 - x + o;
            let (lc, lg) = (l.census[x], l.grad[x]);
            let (rc, rg) = (&r_rev.census[start..][..N], &r_rev.grad[start..][..N]);
            let mut hd = [0u8; N];
            for (h, &r) in hd.iter_mut().zip(rc) {
                *h = lc.hamming(r);
            }
            let mut gd = [0u8; N];
            if W > 0 {
                for (g, &r) in gd.iter_mut().zip(rg) {
                    *g = W * (lg.max(r) - lg.min(r)).min(16);
                }
            }
            for ((c, &h), &g) in c[..N].iter_mut().zip(&hd).zip(&gd) {
                *c = K::from(h) + K::from(g);
            }
            continue;
        }
        if valid > 0 {
            let start = w - 1 - x + o;
            let lc = l.census[x];
            let c = &mut c[..valid];
            for (c, &rc) in c.iter_mut().zip(&r_rev.census[start..][..valid]) {
                *c = K::from(lc.hamming(rc));
            }
            if W > 0 {
                let lg = l.grad[x];
                for (c, &rg) in c.iter_mut().zip(&r_rev.grad[start..][..valid]) {
                    *c = *c + K::from(W * lg.abs_diff(rg).min(16));
                }
            }
        }
        c[valid..].fill(K::from(p.max_cost));
    }
}

/// Horizontal Sobel response / 4 + 128 of a grey image (edges replicated), as `u8`; with
/// `reverse` each row is stored right to left. The interior of each row is one loop over
/// shifted slices (no clamped indices), so that it runs on `i16` lanes.
fn sobel_x(src: &[u8], w: usize, h: usize, reverse: bool, dst: &mut Vec<u8>) {
    dst.resize(w * h, 0);
    let level = |g: i16| (g / 4 + 128).clamp(0, 255) as u8;
    dst.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        let row = |yy: usize| &src[yy * w..][..w];
        let (a, b, c) = (row(y.saturating_sub(1)), row(y), row((y + 1).min(h - 1)));
        let diff = |r: &[u8], x: usize| {
            i16::from(r[(x + 1).min(w - 1)]) - i16::from(r[x.saturating_sub(1)])
        };
        for x in [0, w - 1] {
            out[x] = level(diff(a, x) + 2 * diff(b, x) + diff(c, x));
        }
        if w > 2 {
            let n = w - 2;
            let d = |r: &[u8], x: usize| i16::from(r[x + 2]) - i16::from(r[x]);
            for (x, o) in out[1..][..n].iter_mut().enumerate() {
                *o = level(d(a, x) + 2 * d(b, x) + d(c, x));
            }
        }
        if reverse {
            out.reverse();
        }
    });
}

/// A census code: `u32` (sparse census) or `u64`.
trait Code: Copy + Default + Send + Sync {
    /// The code whose little-endian bytes are `b` (bytes past the code's width are zero).
    fn from_bytes(b: [u8; 8]) -> Self;
    /// Hamming distance.
    fn hamming(self, other: Self) -> u8;
}

impl Code for u32 {
    fn from_bytes(b: [u8; 8]) -> Self {
        u32::from_le_bytes([b[0], b[1], b[2], b[3]])
    }
    #[inline(always)]
    fn hamming(self, other: Self) -> u8 {
        (self ^ other).count_ones() as u8
    }
}

impl Code for u64 {
    fn from_bytes(b: [u8; 8]) -> Self {
        u64::from_le_bytes(b)
    }
    #[inline(always)]
    fn hamming(self, other: Self) -> u8 {
        (self ^ other).count_ones() as u8
    }
}

/// Rows per band are at least `4 * BAND_WARMUP`; each band after the first aggregates this
/// many rows above its own before matching, so that its downward paths start with history.
const BAND_WARMUP: usize = 32;

/// Winner-take-all of one pixel's aggregated costs.
#[derive(Debug, Clone, Copy)]
struct Selector {
    nd: usize,
    uniq: f32,
    /// `0, 1, 2, ..`: lane indices for the masked reductions of [`Self::select`], as data so
    /// that the compiler vectorises them (with constants it turned the search for the first
    /// minimum into a scalar early-exit loop).
    lanes: [i16; 256],
}

/// Bits of a right-pixel claim (`cost << CLAIM_BITS | disparity`) that hold the disparity:
/// `min_disparity + num_disparities` < 2^13.
const CLAIM_BITS: u32 = 13;

impl Selector {
    fn new(c: &StereoConfig) -> Self {
        Self {
            nd: c.num_disparities as usize,
            uniq: 1.0 + c.uniqueness,
            lanes: std::array::from_fn(|i| i as i16),
        }
    }

    /// Verdict, sub-pixel disparity (NaN unless valid) and confidence of left pixel `x` with
    /// costs `t` of disparities `min_d..min_d + nd`, whose minimum is
    /// `best_c`; `border` is the left pixel's border flag, `br` the right row's. A unique
    /// match claims its right pixel in `rkey` (`cost << CLAIM_BITS | disparity`, the cheapest
    /// claim wins).
    #[inline(always)]
    fn select(
        &self,
        t: &[i16],
        best_c: i16,
        x: usize,
        min_d: usize,
        border: bool,
        br: &[bool],
        rkey: &mut [i32],
    ) -> (Verdict, f32, f32) {
        let nd = self.nd;
        if border {
            return (Verdict::Border, f32::NAN, 0.0);
        }
        // The whole range must lie inside the right image: with a truncated range a pixel
        // whose true disparity is cut off matches a wrong, smaller one (far too deep).
        let valid_nd = (x + 1).saturating_sub(min_d).min(nd);
        if valid_nd < nd {
            return (Verdict::OutOfRange, f32::NAN, 0.0);
        }
        let (t, lanes) = (&t[..nd], &self.lanes[..nd]);
        // The first index of the minimum, then the second best over disparities more than
        // 1 px from it: masked minima over all lanes (no data-dependent loop, no store).
        let mut first = i16::MAX;
        for (&v, &d) in t.iter().zip(lanes) {
            first = first.min(if v == best_c { d } else { i16::MAX });
        }
        let best = (first as usize).min(nd - 1);
        let (below, above) = (best as i16 - 1, best as i16 + 1);
        let mut second = i16::MAX;
        for (&v, &d) in t.iter().zip(lanes) {
            second = second.min(if d < below || d > above { v } else { i16::MAX });
        }
        let cm = if best > 0 { t[best - 1] } else { i16::MAX };
        let cp = t.get(best + 1).copied().unwrap_or(i16::MAX);
        let xr = x - min_d - best;
        if br[xr] {
            return (Verdict::Border, f32::NAN, 0.0);
        }
        if (second as f32) < best_c as f32 * self.uniq {
            return (Verdict::Ambiguous, f32::NAN, 0.0);
        }
        let key = (i32::from(best_c) << CLAIM_BITS) | (min_d + best) as i32;
        rkey[xr] = rkey[xr].min(key);
        if best == 0 || best + 1 >= nd {
            return (Verdict::OutOfRange, f32::NAN, 0.0);
        }
        let (cm, c0, cp) = (cm as f32, best_c as f32, cp as f32);
        let denom = cm + cp - 2.0 * c0;
        let offset = if denom > 0.0 {
            ((cm - cp) / (2.0 * denom)).clamp(-0.5, 0.5)
        } else {
            0.0
        };
        let conf = if second > 0 {
            (second - best_c) as f32 / second as f32
        } else {
            0.0
        };
        (Verdict::Valid, (min_d + best) as f32 + offset, conf)
    }
}

/// Right-pixel claims (`cost << CLAIM_BITS | disparity`) to disparities, `u16::MAX` where
/// unclaimed.
fn finish_claims(rkey: &[i32], rbest: &mut [u16]) {
    for (b, &key) in rbest.iter_mut().zip(rkey) {
        *b = if key == i32::MAX {
            u16::MAX
        } else {
            (key & ((1 << CLAIM_BITS) - 1)) as u16
        };
    }
}

/// What every band of [`StereoMatcher::run_five`] reads.
struct FiveContext<'a, T> {
    cl: Codes<'a, T>,
    cr: Codes<'a, T>,
    cost: &'a CostParams,
    grey: &'a [u8],
    bl: &'a [bool],
    br: &'a [bool],
    p: &'a SweepParams,
    sel: Selector,
    /// Each pixel's first disparity.
    offsets: &'a [u16],
}

/// Row buffers of one band of the five-path matcher.
#[derive(Debug, Clone, Default)]
struct BandBuffers {
    /// The downward paths' rows of padded `nd + 2` runs: straight (previous, current), from
    /// up-left (previous, current), from up-right (one row updated in place: the run at `x`
    /// is overwritten after `x - 1` read it, and `x` reads the previous row's `x + 1`).
    rows: [Vec<i16>; 5],
    /// Their per-pixel minima, laid out likewise.
    mins: [Vec<i16>; 5],
    /// The horizontal path's previous and current runs.
    horiz: [Vec<i16>; 2],
    /// A path start: zeros, padded.
    init: Vec<i16>,
    /// One row's costs, widened once here rather than in each of the five paths.
    cost: Vec<i16>,
    sum: Vec<i16>,
    total: Vec<i16>,
    rkey: Vec<i32>,
}

/// One band (output rows `y0..y1`) of the five-path matcher; the output slices hold those rows.
///
/// Row layout: pixel `x`'s run of `nd` values starts at `x * q + S + 1`, `q = nd + 1 + S`, with
/// `S + 1` `PAD`s between runs (written once, never overwritten). With per-pixel bands a
/// neighbour whose first disparity is `s` below this pixel's is read as its padded run moved
/// by `s`: `S = nd + 1` pads on each side cover every shift that still overlaps (larger ones
/// read all `PAD`, i.e. only its minimum + P2), so the shifted read is a slice, not a copy.
/// Without per-pixel bands `S = 0` and the layout is that of one shared pad between runs.
/// `EDGE`: P2 shrinks across intensity edges (`p2_gradient_scale > 0`); a constant, so that
/// the default's P2 is one register rather than a test per path step. `N` > 0: `nd` as a
/// constant (the per-pixel bands), so that each path step is straight-line vector code with
/// no loop (the loops over a run-time `nd` of 16 cost about as much as their body).
#[allow(clippy::too_many_arguments)]
#[inline(never)]
fn five_band<T: Code, const EDGE: bool, const N: usize>(
    ctx: &FiveContext<'_, T>,
    y0: usize,
    y1: usize,
    buf: &mut BandBuffers,
    disp: &mut [f32],
    conf: &mut [f32],
    rbest: &mut [u16],
    verdict: &mut [Verdict],
) {
    let p = ctx.p;
    let w = p.width;
    let nd = if N > 0 { N } else { p.nd };
    let sh = if p.band > 0 { nd + 1 } else { 0 };
    let q = nd + 1 + sh;
    let dp = nd + 2;
    let BandBuffers {
        rows,
        mins,
        horiz,
        init,
        cost,
        sum,
        total,
        rkey,
    } = buf;
    cost.resize(w * nd, 0);
    sum.resize(w * nd, 0);
    total.resize(nd, 0);
    rkey.resize(w, 0);
    // Everything PAD: the path steps write only the values.
    let row_len = w * q + sh + 1;
    for r in rows.iter_mut() {
        r.clear();
        r.resize(row_len, PAD);
    }
    for m in mins.iter_mut() {
        m.resize(w, 0);
    }
    init.clear();
    init.resize(dp, 0);
    init[0] = PAD;
    init[dp - 1] = PAD;
    for t in horiz.iter_mut() {
        t.clear();
        t.resize(q + sh + 1, PAD);
    }
    let init = &init[..];
    let grey = ctx.grey;
    let p2_for = |a: u8, b: u8| -> i16 {
        if EDGE {
            let g = (a as f32 - b as f32).abs();
            ((p.p2 as f32 / (1.0 + g / p.p2_scale)) as i16).max(p.p1)
        } else {
            p.p2
        }
    };
    // The padded run of `buf` at `base` (its values start at `base + S + 1`) seen from a pixel
    // whose first disparity is `o`, the run's being `o_src`.
    let view = |base: usize, o: u16, o_src: u16| -> std::ops::Range<usize> {
        let s = (o as isize - o_src as isize).clamp(-(sh as isize), sh as isize);
        let start = (base + sh).wrapping_add_signed(s);
        start..start + dp
    };
    let start = if y0 == 0 {
        0
    } else {
        y0.saturating_sub(BAND_WARMUP)
    };
    let [up_prev, up_cur, ul_prev, ul_cur, r_ur] = rows;
    let [m_up_prev, m_up_cur, m_ul_prev, m_ul_cur, m_ur] = mins;
    let vals = |x: usize| x * q + sh + 1..x * q + sh + 1 + nd;
    for y in start..y1 {
        let first_row = y == start;
        let offs = &ctx.offsets[y * w..][..w];
        let offs_above = &ctx.offsets[y.saturating_sub(1) * w..][..w];
        cost_row::<T, i16, N>(ctx.cl.row(y, w), ctx.cr.row(y, w), offs, ctx.cost, cost);
        // Forward: left-to-right and the three paths from the row above, summed into `sum`.
        let [h0, h1] = horiz;
        let mut h_min = 0i16;
        for x in 0..w {
            let i = y * w + x;
            let o = offs[x];
            let c = &cost[x * nd..][..nd];
            let s = &mut sum[x * nd..][..nd];
            let g = grey[i];
            let (hp, hc) = if x % 2 == 0 {
                (&h0[..], &mut h1[..])
            } else {
                (&h1[..], &mut h0[..])
            };
            let hc = &mut hc[sh + 1..][..nd];
            h_min = if x > 0 {
                let hp = &hp[view(0, o, offs[x - 1])];
                path_step::<true, _, N>(c, hp, h_min, p.p1, p2_for(g, grey[i - 1]), hc, s)
            } else {
                path_step::<true, _, N>(c, init, 0, p.p1, p.p2, hc, s)
            };
            if first_row {
                for (r, m) in [
                    (&mut *up_cur, &mut *m_up_cur),
                    (&mut *ul_cur, &mut *m_ul_cur),
                    (&mut *r_ur, &mut *m_ur),
                ] {
                    m[x] = path_step::<false, _, N>(c, init, 0, p.p1, p.p2, &mut r[vals(x)], s);
                }
                continue;
            }
            let above = i - w;
            m_up_cur[x] = path_step::<false, _, N>(
                c,
                &up_prev[view(x * q, o, offs_above[x])],
                m_up_prev[x],
                p.p1,
                p2_for(g, grey[above]),
                &mut up_cur[vals(x)],
                s,
            );
            let (src, src_min, p2) = if x > 0 {
                (
                    &ul_prev[view((x - 1) * q, o, offs_above[x - 1])],
                    m_ul_prev[x - 1],
                    p2_for(g, grey[above - 1]),
                )
            } else {
                (init, 0, p.p2)
            };
            m_ul_cur[x] =
                path_step::<false, _, N>(c, src, src_min, p.p1, p2, &mut ul_cur[vals(x)], s);
            // Run `x` is overwritten after `x - 1` read it; `x` reads the previous row's
            // `x + 1`, which starts after run `x`'s values.
            let (head, tail) = r_ur.split_at_mut(vals(x).end);
            let (src, src_min, p2) = if x + 1 < w {
                let base = (x + 1) * q - vals(x).end;
                (
                    &tail[view(base, o, offs_above[x + 1])],
                    m_ur[x + 1],
                    p2_for(g, grey[above + 1]),
                )
            } else {
                (init, 0, p.p2)
            };
            m_ur[x] = path_step::<false, _, N>(c, src, src_min, p.p1, p2, &mut head[vals(x)], s);
        }
        std::mem::swap(up_prev, up_cur);
        std::mem::swap(ul_prev, ul_cur);
        std::mem::swap(m_up_prev, m_up_cur);
        std::mem::swap(m_ul_prev, m_ul_cur);
        if y < y0 {
            continue;
        }
        // Backward: right-to-left, added to the forward sum, then the winner.
        let r = y - y0;
        let (disp, conf, verdict) = (
            &mut disp[r * w..][..w],
            &mut conf[r * w..][..w],
            &mut verdict[r * w..][..w],
        );
        let (bl, br) = (&ctx.bl[y * w..][..w], &ctx.br[y * w..][..w]);
        rkey.fill(i32::MAX);
        let [h0, h1] = horiz;
        let mut h_min = 0i16;
        for ix in 0..w {
            let x = w - 1 - ix;
            let i = y * w + x;
            let o = offs[x];
            let (hp, hc) = if ix % 2 == 0 {
                (&h0[..], &mut h1[..])
            } else {
                (&h1[..], &mut h0[..])
            };
            let hc = &mut hc[sh + 1..][..nd];
            let (hp, p2) = if ix > 0 {
                (&hp[view(0, o, offs[x + 1])], p2_for(grey[i], grey[i + 1]))
            } else {
                (init, p.p2)
            };
            let best_c;
            (h_min, best_c) = step_total::<N>(
                &cost[x * nd..][..nd],
                hp,
                if ix > 0 { h_min } else { 0 },
                p.p1,
                p2,
                hc,
                &sum[x * nd..][..nd],
                total,
            );
            let (v, d, cf) = ctx
                .sel
                .select(total, best_c, x, usize::from(o), bl[x], br, rkey);
            verdict[x] = v;
            disp[x] = d;
            conf[x] = cf;
        }
        finish_claims(rkey, &mut rbest[r * w..][..w]);
    }
}

/// One step of a single path whose result is added to `sum` into `total`; returns the
/// minima of `cur` and of `total`. Same recurrence, padding and `cur` as [`path_step`].
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn step_total<const N: usize>(
    c: &[i16],
    prev: &[i16],
    prev_min: i16,
    p1: i16,
    p2: i16,
    cur: &mut [i16],
    sum: &[i16],
    total: &mut [i16],
) -> (i16, i16) {
    // `N` > 0: the length as a constant (the loop becomes straight-line vector code).
    let n = if N > 0 { N } else { c.len() };
    let c = &c[..n];
    let (lo, mid, hi) = (&prev[..n], &prev[1..][..n], &prev[2..][..n]);
    let cur = &mut cur[..n];
    let (sum, total) = (&sum[..n], &mut total[..n]);
    let cap = prev_min + p2;
    let (mut m, mut mt) = (i16::MAX, i16::MAX);
    for d in 0..n {
        let v = mid[d].min(lo[d].min(hi[d]) + p1).min(cap);
        let l = c[d] + v - prev_min;
        cur[d] = l;
        let t = sum[d] + l;
        total[d] = t;
        m = m.min(l);
        mt = mt.min(t);
    }
    (m, mt)
}

struct SweepParams {
    width: usize,
    height: usize,
    nd: usize,
    eight: bool,
    p1: i16,
    p2: i16,
    p2_scale: f32,
    /// [`StereoConfig::band`] when the offsets differ per pixel, else 0.
    band: usize,
}

/// One step of `N` paths for a pixel: per path
/// `cur = C + min(prev, prev(d±1) + P1, min(prev) + P2) - min(prev)`, and `sum` = the sum
/// over the paths. The paths are fused in one loop over `d` so that the cost is widened and
/// the sum stored once. `prev` and `cur` are padded by one `PAD` on each side. Returns the
/// minimum of each `cur`.
#[inline(always)]
fn step<const N: usize>(
    c: &[u8],
    prev: [&[i16]; N],
    prev_min: [i16; N],
    p1: i16,
    p2: [i16; N],
    cur: [&mut [i16]; N],
    sum: &mut [i16],
) -> [i16; N] {
    let mut m = [i16::MAX; N];
    for (j, cur) in cur.into_iter().enumerate() {
        m[j] = if j == 0 {
            path_step::<true, _, 0>(c, prev[j], prev_min[j], p1, p2[j], &mut cur[1..], sum)
        } else {
            path_step::<false, _, 0>(c, prev[j], prev_min[j], p1, p2[j], &mut cur[1..], sum)
        };
    }
    m
}

/// One path of [`step`]: `cur = C + min(prev, prev(d±1) + P1, min(prev) + P2) - min(prev)`
/// written to `cur` (the values only: `prev` is padded, `cur` is not) and to `sum` (`FIRST`)
/// or added to it; returns the minimum of `cur`. One
/// simple loop over exact-length slices (the d - 1, d, d + 1 views of the padded row), which
/// vectorises; a loop fused over the paths did not.
#[inline(always)]
fn path_step<const FIRST: bool, K: Copy, const N: usize>(
    c: &[K],
    prev: &[i16],
    prev_min: i16,
    p1: i16,
    p2: i16,
    cur: &mut [i16],
    sum: &mut [i16],
) -> i16
where
    i16: From<K>,
{
    // `N` > 0: the length as a constant (the loop becomes straight-line vector code).
    let n = if N > 0 { N } else { c.len() };
    let c = &c[..n];
    let (lo, mid, hi) = (&prev[..n], &prev[1..][..n], &prev[2..][..n]);
    let cur = &mut cur[..n];
    let sum = &mut sum[..n];
    let cap = prev_min + p2;
    let mut m = i16::MAX;
    for d in 0..n {
        let v = mid[d].min(lo[d].min(hi[d]) + p1).min(cap);
        let l = i16::from(c[d]) + v - prev_min;
        cur[d] = l;
        if FIRST {
            sum[d] = l;
        } else {
            sum[d] += l;
        }
        m = m.min(l);
    }
    m
}

/// One sweep over the image: forward (`REV = false`) runs top to bottom, left to right with
/// the left, up, up-left and up-right neighbours; reverse runs the mirror image. In 4-path
/// mode only the horizontal and vertical neighbours are used.
fn sweep<const REV: bool>(
    cost: &[u8],
    grey: &[u8],
    p: &SweepParams,
    buf: &mut SweepBuffers,
    sum: &mut [i16],
) {
    if p.eight {
        sweep_n::<REV, 4>(cost, grey, p, buf, sum);
    } else {
        sweep_n::<REV, 2>(cost, grey, p, buf, sum);
    }
}

/// [`sweep`] with `N` paths: the horizontal one and `N - 1` from the previous row (straight,
/// then the diagonals).
fn sweep_n<const REV: bool, const N: usize>(
    cost: &[u8],
    grey: &[u8],
    p: &SweepParams,
    buf: &mut SweepBuffers,
    sum: &mut [i16],
) {
    let (w, h, nd) = (p.width, p.height, p.nd);
    let dp = nd + 2;
    let SweepBuffers {
        prev,
        cur,
        prev_min,
        cur_min,
        horiz,
        init,
    } = buf;
    // The path start: zeros (L = C) with the padding on both ends.
    let init = &init[..];
    for v in cur
        .iter_mut()
        .chain(prev.iter_mut())
        .flat_map(|r| r.chunks_exact_mut(dp))
    {
        v[0] = PAD;
        v[dp - 1] = PAD;
    }
    let p2_for = |a: u8, b: u8| -> i16 {
        if p.p2_scale > 0.0 {
            let g = (a as f32 - b as f32).abs();
            ((p.p2 as f32 / (1.0 + g / p.p2_scale)) as i16).max(p.p1)
        } else {
            p.p2
        }
    };
    for iy in 0..h {
        let y = if REV { h - 1 - iy } else { iy };
        let py = if REV { y + 1 } else { y.wrapping_sub(1) };
        let first_row = iy == 0;
        let mut h_min = 0i16;
        let [h0, h1] = horiz;
        h0.copy_from_slice(init);
        h1[0] = PAD;
        h1[dp - 1] = PAD;
        for ix in 0..w {
            let x = if REV { w - 1 - ix } else { ix };
            let i = y * w + x;
            let c = &cost[i * nd..][..nd];
            let s = &mut sum[i * nd..][..nd];
            let g = grey[i];
            // Horizontal path from the previous pixel in this row; the two row buffers
            // alternate.
            let (hp, hc) = if ix % 2 == 0 {
                (&h0[..], &mut h1[..])
            } else {
                (&h1[..], &mut h0[..])
            };
            let mut prevs: [&[i16]; N] = [init; N];
            let mut mins = [0i16; N];
            let mut p2s = [p.p2; N];
            prevs[0] = hp;
            mins[0] = h_min;
            if ix > 0 {
                p2s[0] = p2_for(g, grey[if REV { i + 1 } else { i - 1 }]);
            }
            // Vertical and diagonal paths from the previous row (iteration space).
            for dir in 0..N - 1 {
                let src_ix = match dir {
                    0 => Some(ix),
                    1 => ix.checked_sub(1),
                    _ => (ix + 1 < w).then_some(ix + 1),
                };
                if let (Some(sx), false) = (src_ix, first_row) {
                    let sxr = if REV { w - 1 - sx } else { sx };
                    prevs[dir + 1] = &prev[dir][sx * dp..][..dp];
                    mins[dir + 1] = prev_min[dir][sx];
                    p2s[dir + 1] = p2_for(g, grey[py * w + sxr]);
                }
            }
            let mut curs_it = cur.iter_mut();
            let curs: [&mut [i16]; N] = std::array::from_fn(|j| {
                if j == 0 {
                    // Placeholder, replaced below: the horizontal output is `hc`.
                    &mut [][..]
                } else {
                    match curs_it.next() {
                        Some(r) => &mut r[ix * dp..][..dp],
                        None => &mut [][..],
                    }
                }
            });
            let mut curs = curs;
            curs[0] = hc;
            let m = step::<N>(c, prevs, mins, p.p1, p2s, curs, s);
            h_min = m[0];
            for dir in 0..N - 1 {
                cur_min[dir][ix] = m[dir + 1];
            }
        }
        std::mem::swap(prev, cur);
        std::mem::swap(prev_min, cur_min);
    }
}

/// `min` and `max` of two finite values as one `minps` / `maxps` each (`f32::min` also
/// handles NaN, which costs a compare and a blend per lane).
#[inline(always)]
fn fmin(a: f32, b: f32) -> f32 {
    if a < b { a } else { b }
}

#[inline(always)]
fn fmax(a: f32, b: f32) -> f32 {
    if a > b { a } else { b }
}

/// Sorted `(low, middle, high)` of three values (no NaN).
#[inline(always)]
fn sort3(a: f32, b: f32, c: f32) -> (f32, f32, f32) {
    let (l, u) = (fmin(a, b), fmax(a, b));
    (fmin(l, c), fmax(l, fmin(u, c)), fmax(u, c))
}

/// Median of three values (no NaN).
#[inline(always)]
fn med3(a: f32, b: f32, c: f32) -> f32 {
    fmax(fmin(a, b), fmin(fmax(a, b), c))
}

/// Median of nine values (no NaN) given as three triples: sort each, then the median of
/// the largest low, the median middle and the smallest high.
#[inline(always)]
fn median9(win: &[[f32; 3]; 3]) -> f32 {
    let [a, b, c] = win.map(|[p, q, r]| sort3(p, q, r));
    med3(
        fmax(fmax(a.0, b.0), c.0),
        med3(a.1, b.1, c.1),
        fmin(fmin(a.2, b.2), c.2),
    )
}

/// Replaces each finite value of `disp` (rows of `w`) by the median of the finite values in
/// its 3 x 3 window (clipped at the image edges); NaN stays NaN. `buf` is scratch. Windows
/// with nine finite values (most) take a min/max network over sorted columns, computed for
/// runs of `MEDIAN_RUN` pixels at a time on vector lanes; the others (next to a hole or on
/// the image edge) sort what they have.
fn median3_filter(disp: &mut [f32], w: usize, buf: &mut Vec<f32>) {
    const MEDIAN_RUN: usize = 64;
    let h = disp.len() / w;
    buf.clear();
    buf.extend_from_slice(disp);
    let src = &buf[..];
    disp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        // A window with holes (or clipped by the image edge): the median network over the
        // nine values with the missing ones alternately -inf and +inf, the first -inf. With
        // `m` missing, ceil(m / 2) sit below every finite value and floor(m / 2) above, so the
        // fifth of nine is the lower median of the finite ones, with no sort (whose
        // data-dependent branches made this path cost as much as all the others).
        let slow = |x: usize| {
            let mut win = [[0f32; 3]; 3];
            let mut below = true;
            for (dy, col) in win.iter_mut().enumerate() {
                for (dx, v) in col.iter_mut().enumerate() {
                    let (yy, xx) = ((y + dy).wrapping_sub(1), (x + dx).wrapping_sub(1));
                    let d = if yy < h && xx < w {
                        src[yy * w + xx]
                    } else {
                        f32::NAN
                    };
                    *v = if d.is_finite() {
                        d
                    } else {
                        below = !below;
                        if below {
                            f32::INFINITY
                        } else {
                            f32::NEG_INFINITY
                        }
                    };
                }
            }
            median9(&win)
        };
        if y == 0 || y + 1 == h || w < 3 {
            for (x, out) in row.iter_mut().enumerate() {
                if out.is_finite() {
                    *out = slow(x);
                }
            }
            return;
        }
        let (a, b, c) = (
            &src[(y - 1) * w..][..w],
            &src[y * w..][..w],
            &src[(y + 1) * w..][..w],
        );
        for x0 in (1..w - 1).step_by(MEDIAN_RUN) {
            let n = MEDIAN_RUN.min(w - 1 - x0);
            // Sorted columns x0 - 1 .. x0 + n + 1, and whether each holds a NaN.
            let (mut lo, mut mid, mut hi) = (
                [0f32; MEDIAN_RUN + 2],
                [0f32; MEDIAN_RUN + 2],
                [0f32; MEDIAN_RUN + 2],
            );
            let mut hole = [false; MEDIAN_RUN + 2];
            let cols = x0 - 1..x0 + n + 1;
            for ((((((&a, &b), &c), lo), mid), hi), hole) in a[cols.clone()]
                .iter()
                .zip(&b[cols.clone()])
                .zip(&c[cols])
                .zip(&mut lo)
                .zip(&mut mid)
                .zip(&mut hi)
                .zip(&mut hole)
            {
                (*lo, *mid, *hi) = sort3(a, b, c);
                *hole = a.is_nan() | b.is_nan() | c.is_nan();
            }
            let out = &mut row[x0..x0 + n];
            for (j, o) in out.iter_mut().enumerate() {
                let l = fmax(fmax(lo[j], lo[j + 1]), lo[j + 2]);
                let m = med3(mid[j], mid[j + 1], mid[j + 2]);
                let u = fmin(fmin(hi[j], hi[j + 1]), hi[j + 2]);
                let v = med3(l, m, u);
                *o = if o.is_finite() { v } else { f32::NAN };
            }
            for (j, o) in out.iter_mut().enumerate() {
                if (hole[j] | hole[j + 1] | hole[j + 2]) && b[x0 + j].is_finite() {
                    *o = slow(x0 + j);
                }
            }
        }
        for x in [0, w - 1] {
            if row[x].is_finite() {
                row[x] = slow(x);
            }
        }
    });
}

/// Removes connected regions (4-neighbours within `range` disparity) of at most `max_size`
/// pixels; returns how many pixels were removed. One raster pass splits the rows into runs
/// (horizontal neighbours within `range`) and joins the runs that a vertical pair within
/// `range` connects (union-find over runs: `parent`, with each run's size in `size`); a
/// second pass clears the pixels of small regions. `labels` holds each pixel's run.
fn speckle_filter(
    disp: &mut [f32],
    w: usize,
    h: usize,
    max_size: usize,
    range: f32,
    labels: &mut [u32],
    parent: &mut Vec<u32>,
    size: &mut Vec<u32>,
) -> usize {
    const NONE: u32 = u32::MAX;
    fn find(parent: &mut [u32], mut r: u32) -> u32 {
        while parent[r as usize] != r {
            // Path halving.
            let g = parent[parent[r as usize] as usize];
            parent[r as usize] = g;
            r = g;
        }
        r
    }
    parent.clear();
    size.clear();
    for y in 0..h {
        let row = &disp[y * w..][..w];
        let mut cur = NONE;
        // The last pair of runs joined in this row: a vertical link usually repeats it.
        let mut joined = (NONE, NONE);
        for x in 0..w {
            let i = y * w + x;
            let d = row[x];
            if !d.is_finite() {
                labels[i] = NONE;
                cur = NONE;
                continue;
            }
            if cur == NONE || (d - row[x - 1]).abs() > range {
                cur = parent.len() as u32;
                parent.push(cur);
                size.push(0);
            }
            labels[i] = cur;
            size[cur as usize] += 1;
            if y > 0 {
                let up = labels[i - w];
                if up != NONE && (up, cur) != joined && (d - disp[i - w]).abs() <= range {
                    joined = (up, cur);
                    let (a, b) = (find(parent, up), find(parent, cur));
                    if a != b {
                        let (lo, hi) = (a.min(b), a.max(b));
                        parent[hi as usize] = lo;
                    }
                }
            }
        }
    }
    // Region sizes at the roots (a run's root is never after it), then each run's verdict
    // into `size` (1 = remove), last run first so that a root is rewritten after its runs.
    for r in 0..parent.len() {
        let root = find(parent, r as u32);
        parent[r] = root;
        if root as usize != r {
            size[root as usize] += size[r];
        }
    }
    for r in (0..parent.len()).rev() {
        size[r] = u32::from(size[parent[r] as usize] as usize <= max_size);
    }
    let mut removed = 0;
    for (d, &l) in disp.iter_mut().zip(labels.iter()) {
        if l != NONE && size[l as usize] == 1 {
            *d = f32::NAN;
            removed += 1;
        }
    }
    removed
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic pseudo-random numbers in [0, 1) (SplitMix64).
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f32 {
            self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = self.0;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 40) as f32 / (1u64 << 24) as f32
        }
    }

    /// A random texture on a 2-px grid, sampled bilinearly anywhere (continuous, so that a
    /// sub-pixel shift is exact).
    struct Texture {
        grid: Vec<f32>,
        gw: usize,
    }
    impl Texture {
        fn new(w: usize, h: usize, seed: u64) -> Self {
            let gw = w / 2 + 4;
            let gh = h / 2 + 4;
            let mut rng = Rng(seed);
            Self {
                grid: (0..gw * gh).map(|_| 20.0 + 215.0 * rng.next()).collect(),
                gw,
            }
        }
        fn at(&self, x: f32, y: f32) -> u8 {
            let (u, v) = (x / 2.0 + 1.0, y / 2.0 + 1.0);
            let (iu, iv) = (u.floor() as usize, v.floor() as usize);
            let (a, b) = (u - iu as f32, v - iv as f32);
            let g = |i: usize, j: usize| self.grid[j * self.gw + i];
            let top = g(iu, iv) * (1.0 - a) + g(iu + 1, iv) * a;
            let bot = g(iu, iv + 1) * (1.0 - a) + g(iu + 1, iv + 1) * a;
            (top * (1.0 - b) + bot * b).round() as u8
        }
    }

    const W: usize = 192;
    const H: usize = 96;

    fn image(f: impl Fn(usize, usize) -> u8) -> Image<u8> {
        let data = (0..W * H).map(|i| f(i % W, i / W)).collect();
        Image::from_vec(W as u32, H as u32, data).expect("size")
    }

    fn small_config() -> StereoConfig {
        StereoConfig {
            num_disparities: 32,
            speckle_max_size: 20,
            ..Default::default()
        }
    }

    #[test]
    fn sloped_plane_recovered_to_subpixel() {
        // Disparity plane d = A + B x + C y; the right pixel xr sees the left point at
        // x = (xr + A + C y) / (1 - B).
        let (a, b, c) = (6.0f32, 0.05f32, 0.04f32);
        let tex = Texture::new(W + 64, H, 7);
        let left = image(|x, y| tex.at(x as f32, y as f32));
        let right = image(|xr, y| tex.at((xr as f32 + a + c * y as f32) / (1.0 - b), y as f32));
        for paths in [StereoPaths::Four, StereoPaths::Eight, StereoPaths::Five] {
            let mut m = StereoMatcher::new(StereoConfig {
                paths,
                ..small_config()
            })
            .expect("config");
            let mut out = StereoOutput::default();
            let (fx, bl) = (500.0, 0.005);
            let stats = m
                .compute_grey(&left, &right, fx, bl, &mut out)
                .expect("match");
            let mut errs = Vec::new();
            let mut depth_errs = Vec::new();
            for y in 4..H - 4 {
                for x in 40..W - 4 {
                    let truth = a + b * x as f32 + c * y as f32;
                    let d = out.disparity.get(x as u32, y as u32);
                    if d.is_finite() {
                        errs.push((d - truth).abs());
                        let z = out.depth.get(x as u32, y as u32);
                        let zt = (fx * bl) as f32 / truth;
                        depth_errs.push((z - zt).abs() / zt);
                    }
                }
            }
            let total = (H - 8) * (W - 44);
            errs.sort_by(f32::total_cmp);
            let median = errs[errs.len() / 2];
            assert!(
                errs.len() * 10 > total * 9,
                "{paths:?}: coverage {} of {total} ({stats:?})",
                errs.len()
            );
            assert!(median < 0.25, "{paths:?}: median disparity error {median}");
            let p95 = errs[errs.len() * 95 / 100];
            assert!(p95 < 1.0, "{paths:?}: 95th percentile error {p95}");
            assert_eq!(stats.valid, out.depth.count_finite());
        }
    }

    /// Background at disparity 8, a foreground strip (left columns 100..140) at 20: the
    /// background just left of the strip (left columns 88..100) is hidden in the right view.
    fn occlusion_pair() -> (Image<u8>, Image<u8>) {
        let bg = Texture::new(W + 64, H, 11);
        let fg = Texture::new(W + 64, H, 12);
        let in_fg = |x: usize| (100..140).contains(&x);
        let left = image(|x, y| {
            if in_fg(x) {
                fg.at(x as f32, y as f32)
            } else {
                bg.at(x as f32, y as f32)
            }
        });
        let right = image(|xr, y| {
            if in_fg(xr + 20) {
                fg.at((xr + 20) as f32, y as f32)
            } else {
                bg.at((xr + 8) as f32, y as f32)
            }
        });
        (left, right)
    }

    #[test]
    fn lr_check_invalidates_the_occluded_band() {
        let (left, right) = occlusion_pair();
        let band_valid = |lr_max_diff: f32, band: u32| {
            let mut m = StereoMatcher::new(StereoConfig {
                lr_max_diff,
                uniqueness: 0.0,
                speckle_max_size: 0,
                band,
                ..small_config()
            })
            .expect("config");
            let mut out = StereoOutput::default();
            let stats = m
                .compute_grey(&left, &right, 500.0, 0.005, &mut out)
                .expect("match");
            let (mut band, mut band_n, mut bg_ok, mut bg_n) = (0, 0, 0, 0);
            for y in 4..H - 4 {
                for x in 40..W - 4 {
                    let d = out.disparity.get(x as u32, y as u32);
                    if (90..98).contains(&x) {
                        band_n += 1;
                        band += usize::from(d.is_finite());
                    } else if !(86..142).contains(&x) {
                        bg_n += 1;
                        bg_ok += usize::from((d - 8.0).abs() < 0.5);
                    }
                }
            }
            (
                band as f32 / band_n as f32,
                bg_ok as f32 / bg_n as f32,
                stats,
            )
        };
        for band in [0, 8, 16] {
            let (without, _, _) = band_valid(-1.0, band);
            let (with, bg, stats) = band_valid(1.0, band);
            // With 8-disparity bands most of the occluded pixels have their best match on
            // their band's edge (the reduced window around them holds both depths), so they
            // are out of range before the check sees them.
            let least = if band == 8 { 0.7 } else { 0.9 };
            assert!(
                without > least,
                "band {band}: without the check the band is matched somewhere: {without}"
            );
            assert!(
                with < 0.2,
                "band {band}: the check leaves {with} of the occluded band ({stats:?})"
            );
            assert!(bg > 0.9, "band {band}: background kept: {bg}");
            assert!(stats.lr_inconsistent > 0, "band {band}: {stats:?}");
        }
    }

    /// A textured plane shifted by `shift` pixels (no occlusion): every pixel whose whole
    /// disparity range lies in the image gets a disparity.
    fn shifted_pair(w: usize, h: usize, shift: f32, seed: u64) -> (Image<u8>, Image<u8>) {
        let tex = Texture::new(w + 64, h, seed);
        let mk = |f: &dyn Fn(usize, usize) -> u8| {
            let data = (0..w * h).map(|i| f(i % w, i / w)).collect();
            Image::from_vec(w as u32, h as u32, data).expect("size")
        };
        (
            mk(&|x, y| tex.at(x as f32, y as f32)),
            mk(&|x, y| tex.at(x as f32 + shift, y as f32)),
        )
    }

    #[test]
    fn lr_check_keeps_an_unoccluded_shifted_pair() {
        for shift in [8.0f32, 8.5, 13.25] {
            let (left, right) = shifted_pair(W, H, shift, 5);
            for paths in [StereoPaths::Eight, StereoPaths::Five] {
                // The whole range (auto_range would move the cut-off checked below).
                let mut m = StereoMatcher::new(StereoConfig {
                    paths,
                    auto_range: false,
                    ..small_config()
                })
                .expect("config");
                let mut out = StereoOutput::default();
                let stats = m
                    .compute_grey(&left, &right, 500.0, 0.005, &mut out)
                    .expect("match");
                // Columns 31.. have the whole 32-disparity range; skip the census margin.
                let (mut n, mut ok) = (0, 0);
                for y in 4..H - 4 {
                    for x in 31..W - 4 {
                        n += 1;
                        let d = out.disparity.get(x as u32, y as u32);
                        ok += usize::from((d - shift).abs() < 0.5);
                    }
                }
                assert!(
                    ok * 100 >= n * 99,
                    "{paths:?} shift {shift}: {ok} of {n} ({stats:?})"
                );
                assert!(stats.lr_inconsistent * 200 < n, "{paths:?}: {stats:?}");
                // Left of that the range is cut off: no depth rather than a wrong one.
                for y in 0..H as u32 {
                    for x in 0..31 {
                        assert!(out.disparity.get(x, y).is_nan(), "({x}, {y})");
                    }
                }
            }
        }
    }

    #[test]
    fn auto_range_narrows_the_search_and_keeps_the_matches() {
        // 320 x 160 so that the 4x-reduced pair (80 x 40) can hold a 16-disparity search.
        let (w, h) = (320, 160);
        let (left, right) = shifted_pair(w, h, 21.4, 13);
        let run = |auto_range: bool| {
            let mut m = StereoMatcher::new(StereoConfig {
                num_disparities: 64,
                auto_range,
                ..Default::default()
            })
            .expect("config");
            let mut out = StereoOutput::default();
            let stats = m
                .compute_grey(&left, &right, 500.0, 0.005, &mut out)
                .expect("match");
            let range = m.coarse_range();
            (out.disparity, stats, range)
        };
        let (narrow, stats, range) = run(true);
        let (whole, _, _) = run(false);
        let (lo, nd) = range.expect("a narrowed range");
        assert!(nd < 64 && lo <= 21 && lo + nd >= 23, "range {lo} + {nd}");
        // Every pixel the whole range matches (columns 63..) matches the same way.
        let (mut n, mut same, mut right) = (0, 0, 0);
        for y in 4..h - 4 {
            for x in 63..w - 4 {
                let (a, b) = (
                    whole.get(x as u32, y as u32),
                    narrow.get(x as u32, y as u32),
                );
                if a.is_finite() {
                    n += 1;
                    same += usize::from((a - b).abs() < 0.05);
                    right += usize::from((b - 21.4).abs() < 0.5);
                }
            }
        }
        assert!(n * 10 > (h - 8) * (w - 67) * 9, "{n} ({stats:?})");
        assert!(same * 100 >= n * 99, "{same} of {n} ({stats:?})");
        assert!(right * 100 >= n * 99, "{right} of {n} ({stats:?})");
    }

    /// A plane whose disparity runs from `d0` at the left to `d1` at the right edge (the
    /// right pixel `xr` sees the left point at `x = (xr + d0) / (1 - (d1 - d0) / w)`).
    fn slanted_pair(w: usize, h: usize, d0: f32, d1: f32, seed: u64) -> (Image<u8>, Image<u8>) {
        let tex = Texture::new(2 * w, h, seed);
        let slope = (d1 - d0) / w as f32;
        let mk = |f: &dyn Fn(usize, usize) -> u8| {
            let data = (0..w * h).map(|i| f(i % w, i / w)).collect();
            Image::from_vec(w as u32, h as u32, data).expect("size")
        };
        (
            mk(&|x, y| tex.at(x as f32, y as f32)),
            mk(&|xr, y| tex.at((xr as f32 + d0) / (1.0 - slope), y as f32)),
        )
    }

    /// Disparities of `config` on a pair, and the matcher (for its offsets).
    fn match_pair(
        config: StereoConfig,
        left: &Image<u8>,
        right: &Image<u8>,
    ) -> (Image<f32>, StereoMatcher, StereoStats) {
        let mut m = StereoMatcher::new(config).expect("config");
        let mut out = StereoOutput::default();
        let stats = m
            .compute_grey(left, right, 500.0, 0.005, &mut out)
            .expect("match");
        (out.disparity, m, stats)
    }

    #[test]
    fn narrow_bands_match_like_the_whole_range() {
        // Disparity 12 -> 44 px across 320 columns: the bands' starts change from block to
        // block, so every path reads neighbours whose band is shifted against its own.
        let (w, h) = (320, 160);
        let (left, right) = slanted_pair(w, h, 12.0, 44.0, 21);
        let whole = StereoConfig {
            num_disparities: 64,
            auto_range: false,
            ..Default::default()
        };
        let (full, _, _) = match_pair(whole.clone(), &left, &right);
        for band in [8, 16, 32] {
            let (narrow, m, stats) = match_pair(
                StereoConfig {
                    auto_range: true,
                    band,
                    ..whole.clone()
                },
                &left,
                &right,
            );
            // The bands differ per pixel and contain the true disparity.
            let offs = &m.offsets;
            assert!(
                offs.iter().any(|&o| o != offs[0]),
                "band {band}: one offset"
            );
            let (mut n, mut same, mut inside) = (0, 0, 0);
            for y in 4..h - 4 {
                for x in 70..w - 4 {
                    let truth = 12.0 + 32.0 * x as f32 / w as f32;
                    let o = f32::from(offs[y * w + x]);
                    inside += usize::from(o < truth && truth < o + band as f32 - 1.0);
                    let (a, b) = (full.get(x as u32, y as u32), narrow.get(x as u32, y as u32));
                    if a.is_finite() {
                        n += 1;
                        same += usize::from((a - b).abs() < 0.05);
                    }
                }
            }
            let total = (h - 8) * (w - 74);
            assert!(
                inside * 100 >= total * 99,
                "band {band}: {inside} of {total} inside"
            );
            assert!(
                n * 10 > total * 9,
                "band {band}: {n} of {total} ({stats:?})"
            );
            assert!(
                same * 100 >= n * 98,
                "band {band}: {same} of {n} the same ({stats:?})"
            );
        }
    }

    #[test]
    fn narrow_bands_fill_holes_of_the_reduced_match() {
        let (w, h) = (320, 160);
        let (left, right) = slanted_pair(w, h, 12.0, 44.0, 23);
        let config = StereoConfig {
            num_disparities: 64,
            band: 16,
            ..Default::default()
        };
        let (_, mut m, _) = match_pair(config, &left, &right);
        // A hole of 10 x 10 reduced pixels (40 x 40 here) in the reduced match: its bands
        // come from the rings around it and still hold the true disparity.
        let coarse = m.coarse.as_mut().expect("reduced match");
        let cw = coarse.left.width() as usize;
        for cy in 10..20 {
            for cx in 30..40 {
                coarse.out.disparity.data_mut()[cy * cw + cx] = f32::NAN;
            }
        }
        assert!(m.coarse_bands(16));
        for y in 40..80 {
            for x in 120..160 {
                let truth = 12.0 + 32.0 * x as f32 / w as f32;
                let o = f32::from(m.offsets[y * w + x]);
                assert!(o < truth && truth < o + 15.0, "({x}, {y}): {o} for {truth}");
            }
        }
        // No valid reduced match at all: no band to centre anywhere (`run` then searches the
        // whole range).
        let coarse = m.coarse.as_mut().expect("reduced match");
        coarse.out.disparity.data_mut().fill(f32::NAN);
        assert!(!m.coarse_bands(16));
        // And through `compute`: a pair the reduced match cannot match (no texture) falls
        // back to the whole range without a panic.
        let flat = Image::new(w as u32, h as u32, 128u8);
        let (disp, _, stats) = match_pair(
            StereoConfig {
                num_disparities: 64,
                ..Default::default()
            },
            &flat,
            &flat,
        );
        assert_eq!(disp.data().len(), w * h);
        assert_eq!(
            stats.valid,
            disp.data().iter().filter(|d| d.is_finite()).count()
        );
    }

    #[test]
    fn five_path_bands_agree_with_one_band() {
        // 288 rows: two bands on two threads, one on one.
        let (w, h) = (160, 288);
        let (left, right) = shifted_pair(w, h, 9.3, 9);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .expect("pool");
            pool.install(|| {
                let mut m = StereoMatcher::new(small_config()).expect("config");
                let mut out = StereoOutput::default();
                m.compute_grey(&left, &right, 500.0, 0.005, &mut out)
                    .expect("match");
                out.disparity
            })
        };
        let (one, two) = (run(1), run(2));
        let (mut n, mut same) = (0, 0);
        for (a, b) in one.data().iter().zip(two.data()) {
            if a.is_finite() || b.is_finite() {
                n += 1;
                same += usize::from((a - b).abs() < 0.05);
            }
        }
        assert!(n > w * h / 2 && same * 1000 >= n * 995, "{same} of {n}");
    }

    #[test]
    fn median_filter_removes_an_outlier_and_keeps_holes() {
        let (w, h) = (8, 6);
        let mut disp: Vec<f32> = (0..w * h).map(|i| 10.0 + 0.01 * (i % w) as f32).collect();
        disp[2 * w + 3] = 30.0;
        disp[4 * w + 5] = f32::NAN;
        let mut buf = Vec::new();
        median3_filter(&mut disp, w, &mut buf);
        assert!(
            (disp[2 * w + 3] - 10.03).abs() < 0.011,
            "{}",
            disp[2 * w + 3]
        );
        assert!(disp[4 * w + 5].is_nan());
        // Next to the hole the median is over the eight finite neighbours.
        assert!(
            (disp[4 * w + 4] - 10.04).abs() < 0.011,
            "{}",
            disp[4 * w + 4]
        );
        assert!((disp[0] - 10.0).abs() < 0.011);
    }

    #[test]
    fn speckle_filter_removes_an_isolated_blob() {
        let (w, h) = (40, 30);
        let mut disp = vec![10.0f32; w * h];
        // A 4x4 blob far from its surroundings, and a larger 10x10 one.
        for y in 5..9 {
            for x in 5..9 {
                disp[y * w + x] = 30.0;
            }
        }
        for y in 12..22 {
            for x in 20..30 {
                disp[y * w + x] = 40.0 + 0.1 * x as f32;
            }
        }
        let (mut labels, mut region, mut queue) = (vec![0; w * h], Vec::new(), Vec::new());
        let removed = speckle_filter(
            &mut disp,
            w,
            h,
            50,
            1.0,
            &mut labels,
            &mut region,
            &mut queue,
        );
        assert_eq!(removed, 16);
        assert!(disp[6 * w + 6].is_nan());
        assert_eq!(disp[15 * w + 25], 42.5);
        assert_eq!(disp[0], 10.0);
    }

    #[test]
    fn bad_inputs_give_errors() {
        let bad = |c: StereoConfig, field: &str| {
            let err = StereoMatcher::new(c).expect_err("invalid");
            assert!(
                matches!(&err, StereoError::Config { field: f, .. } if *f == field),
                "{err}"
            );
            assert!(err.to_string().contains(field), "{err}");
        };
        bad(
            StereoConfig {
                p2: 5,
                ..Default::default()
            },
            "p2",
        );
        bad(
            StereoConfig {
                census_width: 8,
                ..Default::default()
            },
            "census_width",
        );
        bad(
            StereoConfig {
                num_disparities: 1,
                ..Default::default()
            },
            "num_disparities",
        );
        bad(
            StereoConfig {
                uniqueness: f32::NAN,
                ..Default::default()
            },
            "uniqueness",
        );
        bad(
            StereoConfig {
                gradient_weight: 4,
                ..Default::default()
            },
            "gradient_weight",
        );
        bad(
            StereoConfig {
                band: 12,
                ..Default::default()
            },
            "band",
        );
        for median_passes in [0, 5] {
            bad(
                StereoConfig {
                    median_passes,
                    ..Default::default()
                },
                "median_passes",
            );
        }
        // The checkerboard half of 9x9 is 40 bits: too many for the sparse `u32` codes.
        bad(
            StereoConfig {
                census_height: 9,
                ..Default::default()
            },
            "census_height",
        );
        let bits = |census_width, census_height, census_sparse| {
            StereoConfig {
                census_width,
                census_height,
                census_sparse,
                ..Default::default()
            }
            .census_bits()
        };
        assert_eq!(bits(9, 7, true), 32);
        assert_eq!(bits(7, 7, true), 24);
        assert_eq!(bits(9, 7, false), 62);
        let json = r#"{"num_disparities": 48, "p3": 1}"#;
        assert!(serde_json::from_str::<StereoConfig>(json).is_err());
        let c: StereoConfig = serde_json::from_str(r#"{"paths": "four"}"#).expect("json");
        assert_eq!(c.paths, StereoPaths::Four);
        assert_eq!(c.num_disparities, 64);

        let mut m = StereoMatcher::new(small_config()).expect("config");
        let mut out = StereoOutput::default();
        let a = Image::new(W as u32, H as u32, [0u8; 3]);
        let b = Image::new(W as u32 - 2, H as u32, [0u8; 3]);
        assert!(matches!(
            m.compute(&a, &b, 500.0, 0.005, &mut out),
            Err(StereoError::SizeMismatch { .. })
        ));
        assert!(matches!(
            m.compute(&a, &a, 0.0, 0.005, &mut out),
            Err(StereoError::Geometry { field: "fx", .. })
        ));
        assert!(matches!(
            m.compute(&a, &a, 500.0, f64::NAN, &mut out),
            Err(StereoError::Geometry {
                field: "baseline_m",
                ..
            })
        ));
        let tiny = Image::new(20, 5, [0u8; 3]);
        assert!(matches!(
            m.compute(&tiny, &tiny, 500.0, 0.005, &mut out),
            Err(StereoError::TooSmall { .. })
        ));
    }

    #[test]
    fn black_border_gives_no_depth() {
        let tex = Texture::new(W + 64, H, 3);
        let rgb = |f: &dyn Fn(usize, usize) -> u8| {
            let data = (0..W * H)
                .map(|i| {
                    let (x, y) = (i % W, i / W);
                    let v = if x < 50 { 0 } else { f(x, y) };
                    [v, v, v]
                })
                .collect();
            Image::from_vec(W as u32, H as u32, data).expect("size")
        };
        let left = rgb(&|x, y| tex.at(x as f32, y as f32));
        let right = rgb(&|x, y| tex.at(x as f32 + 8.0, y as f32));
        let mut m = StereoMatcher::new(small_config()).expect("config");
        let mut out = StereoOutput::default();
        let stats = m
            .compute(&left, &right, 500.0, 0.005, &mut out)
            .expect("match");
        for y in 0..H as u32 {
            for x in 0..53 {
                assert!(out.depth.get(x, y).is_nan(), "depth at ({x}, {y})");
            }
        }
        assert!(stats.border > 0 && stats.valid > 0, "{stats:?}");
        // Reuse with the same size: same result.
        let first = out.clone();
        m.compute(&left, &right, 500.0, 0.005, &mut out)
            .expect("match");
        assert_eq!(first.disparity.data().len(), out.disparity.data().len());
        assert!(
            first
                .disparity
                .data()
                .iter()
                .zip(out.disparity.data())
                .all(|(a, b)| a == b || (a.is_nan() && b.is_nan()))
        );
    }
}
