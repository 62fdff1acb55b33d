//! The four-panel picture `edam render --dataset` and the demo write: one input frame, the
//! depth the pipeline had for it, the map seen from that frame's estimated pose (with the
//! frame's own intrinsics, so it lines up with the input where the map and the pose are
//! right), and the overview of the whole map with the camera path ([`render_overview`]).
//!
//! ```text
//! +-------------+-------------+
//! | input frame | its depth   |
//! +-------------+-------------+
//! | map from    | overview    |
//! | its pose    | with path   |
//! +-------------+-------------+
//! ```
//!
//! Depth is coloured near (dark blue) to far (yellow) between its 2nd and 98th percentiles;
//! invalid depth is dark grey. A map that is sharp and in register with the frame in the
//! lower left is the check a reader can make by eye.

use super::raster::{CullMode, RenderError};
use super::view::{ViewCamera, ViewOptions, render_overview, render_view};
use crate::geometry::{PinholeCamera, Pose, TriangleMesh};
use crate::image::{DepthImage, Image, Rgb8Image, resize_bilinear_rgb};

/// What [`render_composite`] draws.
#[derive(Debug, Clone, Copy)]
pub struct CompositeInputs<'a> {
    /// The input frame.
    pub color: &'a Rgb8Image,
    /// Its depth, metres (NaN or non-positive: invalid), at any size.
    pub depth_m: &'a DepthImage,
    /// The frame's camera (intrinsics at the frame's size).
    pub camera: &'a PinholeCamera,
    /// The frame's estimated pose.
    pub world_from_camera: &'a Pose,
    /// The map (world frame).
    pub mesh: &'a TriangleMesh,
    /// The camera path (world frame).
    pub path: &'a [Pose],
}

/// Gap between panels, pixels.
const GAP: u32 = 4;
const GAP_COLOUR: [u8; 3] = [20, 22, 30];
const INVALID_DEPTH: [u8; 3] = [45, 45, 50];

/// Renders the four panels, each `panel_width` wide and as high as the frame's aspect
/// ratio makes it; `options` are the overview's (its width and height are replaced).
pub fn render_composite(
    inputs: &CompositeInputs<'_>,
    panel_width: u32,
    options: &ViewOptions,
) -> Result<Rgb8Image, RenderError> {
    let cam = inputs.camera;
    if cam.width == 0 || cam.height == 0 || panel_width == 0 || panel_width > 8192 {
        return Err(RenderError::InvalidSize {
            width: panel_width,
            height: cam.height,
        });
    }
    let panel_height = ((panel_width as u64 * cam.height as u64) / cam.width as u64).max(1) as u32;
    let (pw, ph) = (panel_width, panel_height);
    let frame = resize_rgb(inputs.color, pw, ph)?;
    let depth = colour_depth(&resize_depth(inputs.depth_m, pw, ph));
    let from_pose = render_view(
        inputs.mesh,
        &[],
        &ViewCamera {
            camera: cam.resized(pw, ph),
            world_from_camera: *inputs.world_from_camera,
            // Seen from inside: whichever side faces the scope.
            cull: CullMode::None,
            radius_m: 0.0,
        },
        options,
    )?;
    let overview = render_overview(
        inputs.mesh,
        inputs.path,
        &ViewOptions {
            width: pw,
            height: ph,
            ..options.clone()
        },
    )?;
    let (w, h) = (2 * pw + GAP, 2 * ph + GAP);
    let mut out = Image::new(w, h, GAP_COLOUR);
    for (panel, x0, y0) in [
        (&frame, 0, 0),
        (&depth, pw + GAP, 0),
        (&from_pose, 0, ph + GAP),
        (&overview, pw + GAP, ph + GAP),
    ] {
        for y in 0..ph {
            for x in 0..pw {
                out.set(x0 + x, y0 + y, panel.get(x, y));
            }
        }
    }
    Ok(out)
}

/// Bilinear resize of an RGB image (the depth network's resize, back to bytes).
fn resize_rgb(src: &Rgb8Image, width: u32, height: u32) -> Result<Rgb8Image, RenderError> {
    let n = width as usize * height as usize;
    let mut planar = vec![0.0f32; 3 * n];
    resize_bilinear_rgb(src, width, height, &mut planar).map_err(|_| RenderError::InvalidSize {
        width: src.width(),
        height: src.height(),
    })?;
    let byte = |v: f32| (255.0 * v).round().clamp(0.0, 255.0) as u8;
    let data = (0..n)
        .map(|i| {
            [
                byte(planar[i]),
                byte(planar[n + i]),
                byte(planar[2 * n + i]),
            ]
        })
        .collect();
    Image::from_vec(width, height, data).map_err(|e| RenderError::InvalidMesh {
        reason: e.to_string(),
    })
}

/// Nearest-neighbour resize of depth (no blending across edges or into invalid pixels).
fn resize_depth(src: &DepthImage, width: u32, height: u32) -> DepthImage {
    let (sw, sh) = (src.width(), src.height());
    let mut out = Image::new(width, height, f32::NAN);
    if sw == 0 || sh == 0 {
        return out;
    }
    for y in 0..height {
        let sy = ((y as u64 * sh as u64 + sh as u64 / 2) / height as u64).min(sh as u64 - 1) as u32;
        for x in 0..width {
            let sx =
                ((x as u64 * sw as u64 + sw as u64 / 2) / width as u64).min(sw as u64 - 1) as u32;
            out.set(x, y, src.get(sx, sy));
        }
    }
    out
}

/// Depth coloured near to far between its 2nd and 98th percentiles.
fn colour_depth(depth_m: &DepthImage) -> Rgb8Image {
    let valid = |d: f32| d.is_finite() && d > 0.0;
    let mut sorted: Vec<f32> = depth_m
        .data()
        .iter()
        .copied()
        .filter(|&d| valid(d))
        .collect();
    let mut out = Image::new(depth_m.width(), depth_m.height(), INVALID_DEPTH);
    if sorted.is_empty() {
        return out;
    }
    sorted.sort_by(f32::total_cmp);
    let at = |q: f64| sorted[((sorted.len() - 1) as f64 * q).round() as usize];
    let (near, far) = (at(0.02), at(0.98));
    let span = (far - near).max(1e-6);
    for y in 0..depth_m.height() {
        for x in 0..depth_m.width() {
            let d = depth_m.get(x, y);
            if valid(d) {
                out.set(x, y, ramp(((d - near) / span).clamp(0.0, 1.0)));
            }
        }
    }
    out
}

/// Dark blue -> teal -> green -> yellow, piecewise linear (monotone in lightness).
fn ramp(t: f32) -> [u8; 3] {
    const STOPS: [(f32, [f32; 3]); 5] = [
        (0.0, [30.0, 20.0, 90.0]),
        (0.3, [35.0, 95.0, 150.0]),
        (0.55, [40.0, 160.0, 130.0]),
        (0.8, [150.0, 210.0, 70.0]),
        (1.0, [250.0, 235.0, 60.0]),
    ];
    let i = STOPS
        .iter()
        .rposition(|s| s.0 <= t)
        .unwrap_or(0)
        .min(STOPS.len() - 2);
    let (t0, c0) = STOPS[i];
    let (t1, c1) = STOPS[i + 1];
    let u = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0);
    std::array::from_fn(|k| (c0[k] + (c1[k] - c0[k]) * u).round() as u8)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion};

    #[test]
    fn the_map_seen_from_the_frames_pose_is_where_the_frame_sees_it() {
        // A 10 cm square 10 cm in front of the camera at the origin, filling the middle of
        // a 64x48 frame: the lower-left panel shows it in the middle, the background around.
        let mesh = TriangleMesh {
            vertices: vec![
                [-0.02, -0.02, 0.1],
                [0.02, -0.02, 0.1],
                [0.02, 0.02, 0.1],
                [-0.02, 0.02, 0.1],
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ..TriangleMesh::default()
        };
        let camera = PinholeCamera {
            fx: 60.0,
            fy: 60.0,
            cx: 31.5,
            cy: 23.5,
            width: 64,
            height: 48,
        };
        let color = Image::new(64, 48, [200u8, 100, 50]);
        let mut depth = Image::new(64, 48, 0.1f32);
        depth.set(0, 0, f32::NAN);
        let pose = Pose::identity();
        let path = [
            pose,
            Pose::from_parts(
                Translation3::new(0.01, 0.0, 0.0),
                UnitQuaternion::identity(),
            ),
        ];
        let inputs = CompositeInputs {
            color: &color,
            depth_m: &depth,
            camera: &camera,
            world_from_camera: &pose,
            mesh: &mesh,
            path: &path,
        };
        let options = ViewOptions {
            parallel: false,
            ..ViewOptions::default()
        };
        let img = render_composite(&inputs, 128, &options).unwrap();
        assert_eq!((img.width(), img.height()), (2 * 128 + GAP, 2 * 96 + GAP));
        // The input, resized: its colour everywhere in the first panel.
        assert_eq!(img.get(64, 48), [200, 100, 50]);
        // The depth: invalid corner grey, the rest one colour.
        assert_eq!(img.get(128 + GAP, 0), INVALID_DEPTH);
        let from_pose = |x: u32, y: u32| img.get(x, 96 + GAP + y);
        // The background is a vertical gradient: compare along one row.
        let background = from_pose(2, 48);
        // The square spans x in 0.2 * 60 * 2 = +-24 px around the centre of the 128-wide panel.
        assert_ne!(
            from_pose(64, 48),
            background,
            "the square is not in the middle"
        );
        assert_eq!(from_pose(64 - 40, 48), background, "the square is too wide");
        assert_ne!(
            from_pose(64 - 20, 48),
            background,
            "the square is too narrow"
        );
        // Gaps between panels.
        assert_eq!(img.get(128 + 1, 10), GAP_COLOUR);
    }

    #[test]
    fn a_frame_of_no_size_is_an_error() {
        let camera = PinholeCamera {
            fx: 1.0,
            fy: 1.0,
            cx: 0.0,
            cy: 0.0,
            width: 0,
            height: 0,
        };
        let img = Image::new(0, 0, [0u8; 3]);
        let depth = Image::new(0, 0, 0.0f32);
        let mesh = TriangleMesh::default();
        let inputs = CompositeInputs {
            color: &img,
            depth_m: &depth,
            camera: &camera,
            world_from_camera: &Pose::identity(),
            mesh: &mesh,
            path: &[],
        };
        assert!(matches!(
            render_composite(&inputs, 64, &ViewOptions::default()),
            Err(RenderError::InvalidSize { .. })
        ));
    }

    #[test]
    fn the_depth_ramp_runs_dark_to_light() {
        let lightness = |c: [u8; 3]| c.iter().map(|&v| v as u32).sum::<u32>();
        let mut last = 0;
        for i in 0..=20 {
            let l = lightness(ramp(i as f32 / 20.0));
            assert!(l >= last, "{i}: {l} < {last}");
            last = l;
        }
    }
}
