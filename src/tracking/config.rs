//! Tracker configuration: one typed struct, a documented [`Default`] (the improved tracker) and
//! [`TrackerConfig::original`] (the EDaM Python tracker as published), so every switch between
//! the two can be measured on its own.

use serde::{Deserialize, Serialize};

use super::TrackingError;

/// The robust function applied to photometric residuals (grey levels, 0-255 scale).
///
/// With `rho` the robust cost, the IRLS weight is `w(r) = rho'(r) / r`; the normal equations
/// are `H = sum w J^T J`, `b = sum w r J^T`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum RobustLoss {
    /// The original EDaM quirk: the residual is clamped to `[-gamma, gamma]` in `b` and in the
    /// cost, but every row keeps weight 1 in `H` (the Jacobian is not zeroed for saturated
    /// residuals), so this is not a true M-estimator.
    OriginalClamp {
        /// Clamp, grey levels (120 in the original).
        gamma: f64,
    },
    /// Plain least squares.
    L2,
    /// Huber: quadratic up to `k`, linear beyond (weight `k / |r|`).
    Huber {
        /// Threshold, grey levels.
        k: f64,
    },
    /// Tukey's biweight: weight `(1 - (r/c)^2)^2` inside `c`, zero beyond.
    Tukey {
        /// Threshold, grey levels.
        c: f64,
    },
}

impl RobustLoss {
    /// `(rho(r), w(r), r_used_in_b)`: the cost term, the IRLS weight for `H` and the residual
    /// value that enters `b = sum w * r_used * J`.
    #[inline]
    pub fn evaluate(&self, r: f64) -> (f64, f64, f64) {
        let a = r.abs();
        match *self {
            RobustLoss::OriginalClamp { gamma } => {
                let rc = r.clamp(-gamma, gamma);
                (0.5 * rc * rc, 1.0, rc)
            }
            RobustLoss::L2 => (0.5 * r * r, 1.0, r),
            RobustLoss::Huber { k } => {
                if a <= k {
                    (0.5 * r * r, 1.0, r)
                } else {
                    (k * (a - 0.5 * k), k / a, r)
                }
            }
            RobustLoss::Tukey { c } => {
                let c2 = c * c;
                if a < c {
                    let t = 1.0 - r * r / c2;
                    (c2 / 6.0 * (1.0 - t * t * t), t * t, r)
                } else {
                    (c2 / 6.0, 0.0, r)
                }
            }
        }
    }

    /// The threshold beyond which a residual counts as an outlier, grey levels.
    pub fn threshold(&self) -> f64 {
        match *self {
            RobustLoss::OriginalClamp { gamma } => gamma,
            RobustLoss::L2 => f64::INFINITY,
            RobustLoss::Huber { k } => 3.0 * k,
            RobustLoss::Tukey { c } => c,
        }
    }
}

/// How a Gauss-Newton step that raises the cost is handled.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum StepControl {
    /// The original: undamped Gauss-Newton; the first step that raises the cost is rejected
    /// and the stage ends.
    StopAtFirstIncrease,
    /// Levenberg-Marquardt: `(H + lambda diag(H)) dx = -b`; a rejected step multiplies
    /// `lambda` by 4 and retries, an accepted one divides it by 4.
    LevenbergMarquardt {
        /// Initial damping.
        initial_lambda: f64,
        /// Consecutive rejections after which the stage ends.
        max_rejections: u32,
    },
}

/// When the current frame becomes the new keyframe.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum KeyframePolicy {
    /// Every `every` frames (`frame_index % every == 0`), as the original's `-fr`. The paper's
    /// keyframe creation ratios 0.1 / 0.2 / 0.5 are `every` = 10 / 5 / 2.
    FixedInterval {
        /// Interval in frames (>= 1).
        every: u32,
    },
    /// A new keyframe when the view has drifted from the keyframe: the fraction of keyframe
    /// points still inside the current image falls below `min_overlap`, the mean optical flow
    /// of the keyframe points exceeds `max_mean_flow_px` (full-resolution pixels), the mean
    /// cost grows past `max_cost_growth` times the cost of the first frame tracked against the
    /// keyframe (costs below 10, an RMS residual of about 4 grey levels, never count as
    /// grown), or `max_interval` frames have passed.
    Adaptive {
        /// Minimum fraction of keyframe points that project inside the image.
        min_overlap: f64,
        /// Maximum mean flow, pixels at level 0.
        max_mean_flow_px: f64,
        /// Maximum ratio of the current cost to the cost just after keyframe creation.
        max_cost_growth: f64,
        /// Hard cap on the keyframe age, frames.
        max_interval: u32,
    },
}

/// Thresholds of the per-frame status.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StatusThresholds {
    /// Below this inlier ratio (inliers / keyframe points at the finest level) the frame is
    /// `Degraded`.
    pub degraded_inlier_ratio: f64,
    /// Below this inlier ratio the frame is `Lost`.
    pub lost_inlier_ratio: f64,
    /// Above this RMS residual (grey levels, inliers and outliers) the frame is `Degraded`.
    pub degraded_rms_residual: f64,
    /// Above this RMS residual the frame is `Lost` (unrelated images give 50 or more).
    pub lost_rms_residual: f64,
    /// Above this condition number of the Jacobi-scaled pose Hessian the frame is `Degraded`
    /// (ten times this: `Lost`).
    pub degraded_condition: f64,
    /// Fewer valid residuals than this: `Lost`.
    pub min_valid_points: usize,
    /// An estimated brightness gain `exp(a)` outside `[1 / x, x]` is implausible between two
    /// frames (the fit explains the image by flattening it): `Lost`.
    pub max_gain_ratio: f64,
    /// A pose that moved faster than this from the last trusted one (m/s, over the time
    /// between their images) is `Lost`, whatever its residuals: an endoscope does not move a
    /// metre a second, a diverging solve does (seen over a lossy link: 100-370 mm between
    /// frames 33 ms apart, published for 0.4 s before the residuals said lost). 0: no gate.
    pub max_speed_m_s: f64,
    /// The same for rotation, rad/s. 0: no gate.
    pub max_angular_speed_rad_s: f64,
}

impl Default for StatusThresholds {
    fn default() -> Self {
        Self {
            degraded_inlier_ratio: 0.5,
            lost_inlier_ratio: 0.15,
            degraded_rms_residual: 25.0,
            lost_rms_residual: 45.0,
            degraded_condition: 1e6,
            min_valid_points: 30,
            max_gain_ratio: 2.0,
            max_speed_m_s: 1.0,
            max_angular_speed_rad_s: 10.0,
        }
    }
}

/// Drift correction: each new keyframe is aligned (photometric + depth) to the recent
/// keyframes and to older ones it overlaps (loop closures); the alignments are edges of a pose
/// graph over the keyframes (`geometry::pose_graph`), optimised after each new keyframe.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GraphSettings {
    /// Turn the keyframe graph on.
    pub enabled: bool,
    /// A new keyframe is aligned to this many of the most recent keyframes (the previous one
    /// included).
    pub window: usize,
    /// At most this many older keyframes (outside the window) are tried as loop closures.
    pub loop_candidates: usize,
    /// An older keyframe is a loop candidate when at least this fraction of its points
    /// project into the new keyframe at the current pose estimates.
    pub min_loop_overlap: f64,
    /// At most this many older keyframes (outside the window, not already candidates) that
    /// *look* like the new one are tried as loop closures, aligned from the same view with no
    /// gate on how far that moves the estimate: what closes a loop once the poses have
    /// drifted past the geometric candidates' reach (`tracking::place`). 0 turns it off.
    pub place_candidates: usize,
    /// A stored keyframe looks like the new one when their thumbnails correlate at least
    /// this much.
    pub place_min_correlation: f64,
    /// Of the keyframes within this much of the best correlation, the oldest is tried first.
    pub place_correlation_tie: f64,
    /// A place alignment counts only when its RMS residual is at most this (the other
    /// alignments' bound is `status.degraded_rms_residual`): with no gate on how far it moves
    /// the estimate, a wrong minimum must not pass as a loop.
    pub place_max_rms_residual: f64,
    /// A reduced job (the worker is short of CPU: the previous-keyframe alignment only) also
    /// aligns its place candidate, if it has one: on a revisit that edge is what holds the
    /// drift, and the window and loop candidates are the ones dropped.
    pub reduced_keeps_place: bool,
    /// Keyframes kept for loop closure; bounds memory and time.
    pub max_stored: usize,
    /// Which stored keyframe goes when the store is full.
    pub eviction: StoreEviction,
    /// An alignment counts when at least this fraction of the in-view points are inliers.
    pub min_inlier_ratio: f64,
    /// An alignment counts when it moves the relative pose by at most this much from the
    /// current estimate: rotation, radians.
    pub max_correction_rad: f64,
    /// The same for translation, metres.
    pub max_correction_m: f64,
    /// Use the depth residual in keyframe-to-keyframe alignment (both have depth).
    pub depth_term: bool,
    /// Huber threshold of loop-closure edges, Mahalanobis units (`sqrt(chi2)`).
    pub loop_huber: f64,
    /// Information of the edges to keyframes other than the previous one, relative to their
    /// Hessian's: alignments over wider baselines suffer more from what the model does not
    /// capture (the light moving with the scope), which their Hessian does not show.
    pub wide_edge_weight: f64,
    /// Alignments run after each tracked frame (0: all of a keyframe's at once, when it is
    /// made). A live tracker sets 1 so that no frame waits for a keyframe's several
    /// alignments; the graph is then optimised a few frames after the keyframe.
    pub alignments_per_frame: usize,
    /// Keyframe-to-keyframe alignment stops at this pyramid level (0 = full resolution): the
    /// alignments run in the tracker's loop, several per keyframe, and level 1 costs a quarter.
    pub finest_level: u32,
    /// The alignments and the optimisation run elsewhere (the tracker node's worker thread):
    /// the tracker only hands each new keyframe out (`Tracker::take_graph_job`) and adopts the
    /// corrections between frames (`Tracker::adopt_graph_correction`);
    /// `alignments_per_frame` is then unused.
    pub on_worker: bool,
}

impl Default for GraphSettings {
    fn default() -> Self {
        Self {
            enabled: true,
            window: 4,
            loop_candidates: 2,
            min_loop_overlap: 0.5,
            place_candidates: 1,
            place_min_correlation: 0.9,
            place_correlation_tie: 0.01,
            // Hamlyn 0-249 bounced 30 times: of the place alignments that passed the usual
            // gates, 30 % were off the depth-aided tracker's relative pose by more than 3 mm
            // or 2 degrees; of those with RMS at most 10, 5 % (ARCHITECTURE.md, "Place
            // recognition").
            place_max_rms_residual: 10.0,
            // Tune bounce (0-249 x 6, network depth, `edam track-live` depth 2-4 x graph
            // 2-4 frames late), one job in 3 in full: revisit drift 6.93 -> 5.09 mm; one in
            // 10: 6.86 -> 4.93 (every job in full: 5.75), for 20 % more graph time than
            // reduced jobs alone (ARCHITECTURE.md, "Place recognition").
            reduced_keeps_place: true,
            max_stored: 300,
            min_inlier_ratio: 0.5,
            max_correction_rad: 0.1,
            max_correction_m: 0.02,
            depth_term: true,
            loop_huber: 30.0,
            wide_edge_weight: 1.0,
            alignments_per_frame: 0,
            finest_level: 0,
            on_worker: false,
            // Revisits: `edam track-live` on Hamlyn frames 0-249 bounced 30 times (network
            // depth 3 frames late), revisit drift median 12.5 mm against 27.2 with `oldest`
            // (ARCHITECTURE.md, "The keyframe store keeps one keyframe per view").
            eviction: StoreEviction::Coverage,
        }
    }
}

/// Which stored keyframe the keyframe graph drops when its store is full.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum StoreEviction {
    /// The oldest (a sliding window): a revisit after `max_stored` keyframes finds no loop
    /// partner from the first visit, only recent keyframes that have drifted with it.
    Oldest,
    /// The newer of the two stored keyframes closest in pose (translation plus rotation times
    /// `step_scale_m`), never the first nor the `window` newest: the store keeps one keyframe
    /// per view, so revisits close loops to the first visit however long the run.
    Coverage,
}

/// Per-level optimisation settings.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LevelSettings {
    /// Iteration cap of each stage at this level.
    pub max_iterations: u32,
    /// Converged when the step is below this: `|omega|` rad + `|upsilon| / depth scale`
    /// (see [`TrackerConfig::step_scale_m`]).
    pub min_step: f64,
    /// Converged when the relative cost decrease of an accepted step is below this.
    pub min_relative_decrease: f64,
    /// At most this many keyframe points at this level (`0` = all valid pixels); chosen by
    /// gradient magnitude on a grid, as DSO.
    pub max_points: usize,
}

impl Default for LevelSettings {
    fn default() -> Self {
        Self {
            max_iterations: 10,
            min_step: 1e-5,
            min_relative_decrease: 1e-4,
            max_points: 0,
        }
    }
}

/// All tracker settings. `Default` is the improved tracker; [`TrackerConfig::original`] is the
/// published one.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrackerConfig {
    /// Pyramid levels used (1 = full resolution only). Level `l` has `1 / 2^l` resolution.
    pub levels: u32,
    /// Settings per level, index 0 = full resolution; missing entries repeat the last.
    pub level_settings: Vec<LevelSettings>,
    /// The original warps the *full-resolution* keyframe into every current-image level; when
    /// false the keyframe is pyramided too and level `l` uses keyframe level `l`.
    pub keyframe_full_resolution: bool,
    /// A 3-DoF rotation-only stage at the coarsest level before the SE(3) stages (the paper).
    pub rotation_stage: bool,
    /// The robust function of the photometric residual.
    pub robust: RobustLoss,
    /// Rejecting or damping cost-raising steps.
    pub step_control: StepControl,
    /// Estimate a per-frame affine brightness change `I_cur ~ exp(a) I_kf + b` jointly with the
    /// pose (DSO, Engel et al. 2018), for the light that moves with the endoscope.
    pub affine_brightness: bool,
    /// Weight of the Gaussian prior `w/2 (a^2 + (b / 255)^2)` that keeps `a` and `b` near zero,
    /// in units of the mean robust cost; it regularises frames with little texture. With the
    /// default 100, a gain change of 20 % costs about as much as a 2-grey-level residual.
    pub affine_prior_weight: f64,
    /// Add the depth residual `Z_cur(pi(T X)) - (T X)_z` when the current frame has depth.
    pub depth_residual: bool,
    /// Scale of the depth residual: metres that count as one grey level.
    pub depth_sigma_m: f64,
    /// Depth at which `depth_sigma_m` holds when the noise grows with depth squared (stereo);
    /// 0 = constant `depth_sigma_m`.
    pub depth_sigma_ref_m: f64,
    /// Initialise each frame with a constant-velocity prediction instead of the previous pose.
    pub constant_velocity: bool,
    /// Keyframe policy.
    pub keyframe: KeyframePolicy,
    /// Image margin (pixels at level 0, divided by `2^level` at coarser levels) that projected
    /// points must keep from the border (12 in the original).
    pub margin_px: f64,
    /// Exclude keyframe pixels whose grey level is at most this (the original keeps `> 0`).
    pub min_keyframe_intensity: f32,
    /// Exclude keyframe pixels at or above this grey level (specular highlights); 256 = off.
    pub max_keyframe_intensity: f32,
    /// Mask the black border of rectified frames (`image::black_border_mask`).
    pub mask_black_border: bool,
    /// Keyframe pixels whose brightest channel is at least this (0-255) are specular
    /// highlights and are masked, grown by `specular_dilate_px` (`image::add_specular_mask`);
    /// 256 = off.
    pub specular_level: u16,
    /// Growth of the specular mask, level-0 pixels (the highlight's blurred rim moves with it).
    pub specular_dilate_px: u32,
    /// Minimum gradient magnitude (grey levels / pixel) of a selected point.
    pub min_gradient: f32,
    /// Typical scene depth used to compare translation steps with rotation steps, metres.
    pub step_scale_m: f64,
    /// Residuals below this magnitude (grey levels) count as inliers for the status.
    pub inlier_residual: f64,
    /// Status thresholds.
    pub status: StatusThresholds,
    /// Drift correction by a keyframe pose graph.
    pub graph: GraphSettings,
    /// A frame lost against the newest keyframe is tried against the one before it (live,
    /// where keyframes come from late depth; see `Tracker`). Only lost frames pay for it.
    pub fallback_keyframe: bool,
    /// A frame lost when aligned from the constant-velocity prediction is aligned once more
    /// from the last trusted pose (no motion), before the fallback keyframe is tried. Where
    /// the camera turns back (the extrapolation points the wrong way) against a keyframe far
    /// behind (depth late on a slow CPU), the solve from the prediction slid into a wrong
    /// minimum that the speed gate refused: 137-1400 mm from the last pose, every point in
    /// view, inlier ratio near 1 (`edam track-live` on Hamlyn, ARCHITECTURE.md, "Lost frames
    /// on a slow CPU"). Only lost frames pay for it.
    pub retry_from_last_pose: bool,
    /// ... a `Degraded` frame too (needs `retry_from_last_pose`); the retry is taken only
    /// where its status is better. The same wrong minimum is often only `Degraded` (on the
    /// synthetic plane an RMS residual of 41 against the 45 that is lost). `edam track-live`
    /// with depth 20-45 frames late, 36 runs: frames lost 62 -> 57 (tune bounce), 70 -> 19
    /// (report bounce), drift mean 113 -> 102 and 90 -> 70 mm. Each degraded frame pays a
    /// second alignment: a video that stays degraded doubles the tracking time.
    pub retry_degraded: bool,
    /// A frame whose depth came after it was tracked (live: the depth network's latency) is
    /// re-aligned against the keyframe, now with its depth (the depth residual, as a frame
    /// tracked with its depth is), before it becomes the keyframe at that pose. Without it a
    /// live keyframe's pose is photometric only, and the photometric term alone drifts on
    /// real video (ARCHITECTURE.md, "Late keyframes are re-aligned with their depth"). Needs
    /// `depth_residual`.
    pub refine_late_keyframes: bool,
    /// Use rayon over point chunks; false runs single-threaded and bit-for-bit deterministic.
    pub parallel: bool,
}

impl Default for TrackerConfig {
    /// The improved tracker: 3 levels with a pyramided keyframe and gradient-selected points
    /// (at most 3000 / 2000 / 1500 at levels 0 / 1 / 2), rotation stage at the coarsest level, Huber IRLS (k = 10
    /// grey levels), Levenberg-Marquardt, affine brightness, constant velocity, the depth
    /// residual whenever the current frame has depth (stereo), weighted so that it dominates
    /// (`depth_sigma_m` 0.01 mm: on real Hamlyn video the photometric term alone drifts, the
    /// light moving with the scope; see ARCHITECTURE.md), specular highlights masked (>= 250,
    /// grown by 3 px), the keyframe pose graph on, adaptive keyframes (at least every 5 frames: with the co-located light, appearance changes
    /// that the affine model cannot explain grow with the keyframe distance), 8 px margin.
    fn default() -> Self {
        Self {
            levels: 3,
            level_settings: vec![
                LevelSettings {
                    max_iterations: 8,
                    min_step: 2e-5,
                    min_relative_decrease: 1e-3,
                    max_points: 3000,
                },
                LevelSettings {
                    max_iterations: 10,
                    min_step: 2e-5,
                    min_relative_decrease: 1e-3,
                    max_points: 2000,
                },
                LevelSettings {
                    max_iterations: 15,
                    min_step: 2e-5,
                    min_relative_decrease: 1e-3,
                    max_points: 1500,
                },
            ],
            keyframe_full_resolution: false,
            rotation_stage: true,
            robust: RobustLoss::Huber { k: 10.0 },
            step_control: StepControl::LevenbergMarquardt {
                initial_lambda: 1e-4,
                max_rejections: 4,
            },
            affine_brightness: true,
            affine_prior_weight: 100.0,
            depth_residual: true,
            depth_sigma_m: 0.00001,
            depth_sigma_ref_m: 0.0,
            constant_velocity: true,
            keyframe: KeyframePolicy::Adaptive {
                min_overlap: 0.7,
                max_mean_flow_px: 20.0,
                max_cost_growth: 2.0,
                max_interval: 5,
            },
            margin_px: 8.0,
            min_keyframe_intensity: 0.0,
            max_keyframe_intensity: 256.0,
            mask_black_border: true,
            specular_level: 250,
            specular_dilate_px: 3,
            min_gradient: 2.0,
            step_scale_m: 0.05,
            inlier_residual: 30.0,
            status: StatusThresholds::default(),
            graph: GraphSettings::default(),
            fallback_keyframe: true,
            retry_from_last_pose: true,
            retry_degraded: true,
            refine_late_keyframes: true,
            parallel: true,
        }
    }
}

impl TrackerConfig {
    /// The default tracker as it was before it was tuned on real video (session 4): the
    /// photometric term alone (even when every frame has depth), no specular mask, no keyframe
    /// graph. Kept as the "before" row of the benchmarks.
    pub fn photometric() -> Self {
        Self {
            depth_residual: false,
            depth_sigma_m: 0.001,
            specular_level: 256,
            specular_dilate_px: 0,
            graph: GraphSettings {
                enabled: false,
                ..GraphSettings::default()
            },
            fallback_keyframe: false,
            retry_from_last_pose: false,
            retry_degraded: false,
            refine_late_keyframes: false,
            ..Self::default()
        }
    }

    /// The original EDaM tracker (`apps/tracking_ours`): 2 levels, full-resolution keyframe
    /// with every valid pixel, rotation-only stage, clamp at 120 grey levels with the Jacobian
    /// kept, undamped Gauss-Newton stopping at the first cost increase, 150 iterations per
    /// stage, previous pose as initialisation, keyframe every 2 frames, 12 px margin, no
    /// black-border mask (only `I_kf > 0`).
    ///
    /// Known differences: the original stops on `|delta (sum (r/N)^2)| < 1e-8` (an absolute
    /// threshold on a cost divided by N^2); here a relative decrease of 1e-6 stands for it,
    /// and keyframe frames are tracked with the same two levels rather than at full
    /// resolution only.
    pub fn original() -> Self {
        let level = LevelSettings {
            max_iterations: 150,
            min_step: 0.0,
            min_relative_decrease: 1e-6,
            max_points: 0,
        };
        Self {
            levels: 2,
            level_settings: vec![level],
            keyframe_full_resolution: true,
            rotation_stage: true,
            robust: RobustLoss::OriginalClamp { gamma: 120.0 },
            step_control: StepControl::StopAtFirstIncrease,
            affine_brightness: false,
            affine_prior_weight: 0.0,
            depth_residual: false,
            depth_sigma_m: 0.001,
            depth_sigma_ref_m: 0.0,
            constant_velocity: false,
            keyframe: KeyframePolicy::FixedInterval { every: 2 },
            margin_px: 12.0,
            min_keyframe_intensity: 0.0,
            max_keyframe_intensity: 256.0,
            mask_black_border: false,
            specular_level: 256,
            specular_dilate_px: 0,
            min_gradient: 0.0,
            step_scale_m: 0.05,
            inlier_residual: 30.0,
            status: StatusThresholds::default(),
            graph: GraphSettings {
                enabled: false,
                ..GraphSettings::default()
            },
            // The original has none.
            fallback_keyframe: false,
            retry_from_last_pose: false,
            retry_degraded: false,
            refine_late_keyframes: false,
            parallel: true,
        }
    }

    /// The settings of level `level` (the last entry repeats).
    pub fn level(&self, level: u32) -> LevelSettings {
        let n = self.level_settings.len();
        if n == 0 {
            return LevelSettings::default();
        }
        self.level_settings[(level as usize).min(n - 1)]
    }

    /// Checks ranges; the tracker refuses an invalid configuration.
    pub fn validate(&self) -> Result<(), TrackingError> {
        let bad = |field: &'static str, expected: &'static str| {
            Err(TrackingError::InvalidConfig { field, expected })
        };
        if self.levels == 0 || self.levels > 6 {
            return bad("levels", "1 to 6");
        }
        if self.level_settings.is_empty() {
            return bad("level_settings", "at least one entry");
        }
        if let KeyframePolicy::FixedInterval { every: 0 } = self.keyframe {
            return bad("keyframe.every", ">= 1");
        }
        if let KeyframePolicy::Adaptive {
            max_interval: 0, ..
        } = self.keyframe
        {
            return bad("keyframe.max_interval", ">= 1");
        }
        let positive = |v: f64| v.is_finite() && v > 0.0;
        match self.robust {
            RobustLoss::OriginalClamp { gamma: t }
            | RobustLoss::Huber { k: t }
            | RobustLoss::Tukey { c: t }
                if !positive(t) =>
            {
                return bad("robust", "a positive finite threshold");
            }
            _ => {}
        }
        if !(self.margin_px.is_finite() && self.margin_px >= 0.0) {
            return bad("margin_px", ">= 0");
        }
        if !positive(self.step_scale_m) {
            return bad("step_scale_m", "> 0");
        }
        if self.depth_residual && !positive(self.depth_sigma_m) {
            return bad("depth_sigma_m", "> 0 when depth_residual is on");
        }
        if !(self.affine_prior_weight.is_finite() && self.affine_prior_weight >= 0.0) {
            return bad("affine_prior_weight", ">= 0");
        }
        let gate = |v: f64| v.is_finite() && v >= 0.0;
        if !gate(self.status.max_speed_m_s) {
            return bad("status.max_speed_m_s", ">= 0 (0: no gate)");
        }
        if !gate(self.status.max_angular_speed_rad_s) {
            return bad("status.max_angular_speed_rad_s", ">= 0 (0: no gate)");
        }
        let g = &self.graph;
        if !(g.place_min_correlation.is_finite() && g.place_min_correlation.abs() <= 1.0) {
            return bad("graph.place_min_correlation", "-1 to 1");
        }
        if !gate(g.place_correlation_tie) {
            return bad("graph.place_correlation_tie", ">= 0");
        }
        if !positive(g.place_max_rms_residual) {
            return bad("graph.place_max_rms_residual", "> 0");
        }
        Ok(())
    }
}
