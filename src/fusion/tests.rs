//! Fusion of an analytic sphere seen from all around: surface accuracy, shared vertices,
//! watertightness, orientation and incremental chunk meshing.

use std::collections::HashMap;

use nalgebra::Vector3;

use super::test_scene::{
    gradient_color, look_at, plate_depth, sphere_depth, test_camera, tube_depth, views_all_around,
};
use super::*;
use crate::geometry::TriangleMesh;

const RADIUS_M: f64 = 0.02;

/// Exact depth; 14 views, each seeing much of the sphere obliquely: with the two-voxel band
/// of [`TsdfConfig::exact_depth`] some cubes straddling the surface never get all 8 corners
/// observed (measured: 144 of 22572 edges on a hole border); three voxels close them all.
fn sphere_config() -> TsdfConfig {
    TsdfConfig {
        voxel_size_m: 0.001,
        truncation_m: 0.004,
        parallel: false,
        behind_band_voxels: 3.0,
        ..TsdfConfig::default().exact_depth()
    }
}

fn fuse_views(volume: &mut TsdfVolume, views: &[Vector3<f64>]) {
    let camera = test_camera();
    let centre = Vector3::zeros();
    let color = gradient_color(&camera);
    for dir in views {
        let pose = look_at(&centre, dir, 0.06);
        let depth = sphere_depth(&camera, &pose, &centre, RADIUS_M);
        volume
            .integrate(&camera, &pose, &depth, Some(&color))
            .expect("integrates");
    }
}

pub(crate) fn fused_sphere() -> TsdfVolume {
    let mut volume = TsdfVolume::new(sphere_config()).expect("valid");
    fuse_views(&mut volume, &views_all_around());
    volume
}

fn v3(p: [f32; 3]) -> Vector3<f64> {
    Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
}

fn edge_counts(mesh: &TriangleMesh) -> HashMap<(u32, u32), (u32, u32)> {
    // Undirected edge -> (uses as a->b with a < b, uses as b->a).
    let mut edges: HashMap<(u32, u32), (u32, u32)> = HashMap::new();
    for t in &mesh.triangles {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            let e = edges.entry((a.min(b), a.max(b))).or_default();
            if a < b {
                e.0 += 1;
            } else {
                e.1 += 1;
            }
        }
    }
    edges
}

#[test]
fn sphere_vertices_lie_on_the_surface() {
    let mesh = fused_sphere().extract_mesh();
    mesh.validate().expect("consistent mesh");
    assert!(
        mesh.triangles.len() > 1000,
        "{} triangles",
        mesh.triangles.len()
    );
    let signed: Vec<f64> = mesh
        .vertices
        .iter()
        .map(|&v| v3(v).norm() - RADIUS_M)
        .collect();
    let n = signed.len() as f64;
    let bias = signed.iter().sum::<f64>() / n;
    let mean = signed.iter().map(|e| e.abs()).sum::<f64>() / n;
    let max = signed.iter().map(|e| e.abs()).fold(0.0, f64::max);
    // A pixel covers 0.5 mm at 40 mm (f = 80 px). The z-depth difference of the nearest pixel
    // errs by up to half a pixel times the surface slope, large at grazing views (measured
    // with SdfMode::AlongZ and the whole truncation behind: bias 0.021 mm, mean 0.069 mm,
    // max 0.35 mm). The pixel's tangent plane removes that; what is left is the sphere's
    // curvature: the plane lies outside a convex surface, so voxels beside the pixel's point
    // read slightly too far inside and the zero level moves out (measured: bias 0.019 mm,
    // mean 0.020 mm, max 0.13 mm). The bounds leave room for float reordering but catch a
    // half-pixel shift (0.25 mm) or a sign error.
    assert!(bias.abs() < 3e-5, "bias {bias} m");
    assert!(mean < 3e-5, "mean error {mean} m");
    assert!(max < 2.5e-4, "max error {max} m");
}

#[test]
fn sphere_mesh_is_watertight_with_shared_vertices() {
    let volume = fused_sphere();
    let mesh = volume.extract_mesh();
    // No two vertices at the same place: border vertices are shared, not duplicated.
    let mut positions: Vec<[u32; 3]> = mesh.vertices.iter().map(|v| v.map(f32::to_bits)).collect();
    positions.sort_unstable();
    positions.dedup();
    assert_eq!(positions.len(), mesh.vertices.len(), "duplicate vertices");
    // Closed and consistently oriented: every edge is used once in each direction.
    let edges = edge_counts(&mesh);
    let bad: Vec<_> = edges.iter().filter(|(_, c)| **c != (1, 1)).collect();
    assert!(
        bad.is_empty(),
        "{} of {} edges not manifold",
        bad.len(),
        edges.len()
    );
    // A sphere: Euler characteristic V - E + F = 2.
    let euler = mesh.vertices.len() as i64 - edges.len() as i64 + mesh.triangles.len() as i64;
    assert_eq!(euler, 2);
    // The mesh spans many blocks, so block borders were crossed.
    assert!(volume.block_count() > 50);
}

#[test]
fn sphere_normals_and_triangles_point_outwards() {
    let mesh = fused_sphere().extract_mesh();
    for (v, n) in mesh.vertices.iter().zip(&mesh.normals) {
        let radial = v3(*v).normalize();
        // Central differences on a 1 mm lattice of a 20 mm sphere, with the staircase noise of
        // the pixel rounding: measured at least 0.949 (18 degrees); 0.9 = 26 degrees.
        assert!(radial.dot(&v3(*n)) > 0.9, "normal {n:?} at {v:?}");
    }
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| v3(mesh.vertices[i as usize]));
        let normal = (b - a).cross(&(c - a));
        assert!(normal.dot(&a) > 0.0, "triangle {t:?} faces inwards");
    }
    // Colours come from the image (green channel constant 128).
    assert!(mesh.colors.iter().all(|c| c[1] == 128));
}

#[test]
fn parallel_extraction_matches_serial() {
    let mut volume = fused_sphere();
    let serial = volume.extract_mesh();
    volume.set_parallel(true);
    assert_eq!(volume.extract_mesh(), serial);
}

/// Triangles as sorted triples of bit patterns of their vertex positions.
fn triangle_set(mesh: &TriangleMesh) -> Vec<[[u32; 3]; 3]> {
    let mut tris: Vec<[[u32; 3]; 3]> = mesh
        .triangles
        .iter()
        .map(|t| {
            let mut c = t.map(|i| mesh.vertices[i as usize].map(f32::to_bits));
            // Rotate so the smallest corner comes first (keeps orientation).
            let first = (0..3).min_by_key(|&k| c[k]).unwrap_or(0);
            c.rotate_left(first);
            c
        })
        .collect();
    tris.sort_unstable();
    tris
}

#[test]
fn incremental_chunks_equal_full_extraction() {
    let views = views_all_around();
    let mut volume = TsdfVolume::new(sphere_config()).expect("valid");
    let mut mesher = ChunkMesher::new(2).expect("valid");
    let mut published: HashMap<ChunkId, MeshChunk> = HashMap::new();
    fuse_views(&mut volume, &views[..7]);
    let first = mesher.update(&volume);
    assert!(!first.is_empty());
    for chunk in first {
        assert_eq!(chunk.version, 1);
        published.insert(chunk.id, chunk);
    }
    assert!(
        mesher.update(&volume).is_empty(),
        "nothing changed, nothing re-meshed"
    );
    fuse_views(&mut volume, &views[7..8]);
    let second = mesher.update(&volume);
    assert!(!second.is_empty());
    assert!(
        second.len() < published.len() + 8,
        "one view re-meshes only part of the map"
    );
    let total_chunks = {
        let mut ids: Vec<ChunkId> = published.keys().copied().collect();
        ids.extend(second.iter().map(|c| c.id));
        ids.sort_unstable();
        ids.dedup();
        ids.len()
    };
    assert!(
        second.len() < total_chunks,
        "{} of {total_chunks}",
        second.len()
    );
    for chunk in second {
        if let Some(old) = published.get(&chunk.id) {
            assert_eq!(chunk.version, old.version + 1);
        }
        published.insert(chunk.id, chunk);
    }
    let merged = merge_chunks(published.values());
    assert_eq!(triangle_set(&merged), triangle_set(&volume.extract_mesh()));
}

#[test]
fn memory_grows_with_surface_not_volume() {
    let volume = fused_sphere();
    let mesh = volume.extract_mesh();
    let area_cm2 = mesh.area_m2() * 1e4;
    let bytes_per_cm2 = volume.memory_bytes() as f64 / area_cm2;
    // A block of 8 mm covers 0.64 cm^2 of surface, and the truncation band (+-4 mm along
    // rays from 14 directions) is 2 to 3 blocks thick: about 4 blocks of 6 KiB per cm^2.
    // Marching cubes' facets zig-zag around the sphere: a few percent more area (measured 2.7).
    let sphere_cm2 = 4.0 * std::f64::consts::PI * 4.0;
    assert!(
        (area_cm2 / sphere_cm2 - 1.0).abs() < 0.05,
        "area {area_cm2}"
    );
    assert!(
        bytes_per_cm2 < 100.0 * 1024.0,
        "{bytes_per_cm2} bytes per cm^2"
    );
}

/// The classic projective TSDF of the original code: z-depth differences of the nearest
/// pixel, updated up to a whole truncation behind the surface.
fn classic(config: TsdfConfig) -> TsdfConfig {
    TsdfConfig {
        sdf_mode: SdfMode::AlongZ,
        behind_band_voxels: config.truncation_m / config.voxel_size_m,
        ..config
    }
}

/// Signed errors (positive towards the axis, i.e. in free space) of the mesh vertices of a
/// cylinder of radius 10 mm seen from inside, 20 frames moving 1 mm each along the axis with
/// a wobble, at 0.5 mm voxels and EDaM's 5 mm truncation; vertices between 25 mm (the wall
/// seen at 17 to 40 degrees from grazing) and 6 mm before the end cap.
fn tube_errors(config: TsdfConfig) -> Vec<f64> {
    let camera = test_camera();
    let (radius, cap) = (0.01, 0.05);
    let mut volume = TsdfVolume::new(config).expect("valid");
    for k in 0..20 {
        let t = k as f64 / 20.0;
        let pose = crate::geometry::Pose::new(
            Vector3::new(
                0.002 * (3.0 * t).sin(),
                -0.001 + 0.002 * t,
                0.001 * k as f64,
            ),
            Vector3::new(0.05 * (5.0 * t).sin(), 0.04 * (4.0 * t).cos(), 0.3 * t),
        );
        let depth = tube_depth(&camera, &pose, radius, cap);
        volume.integrate(&camera, &pose, &depth, None).expect("ok");
    }
    volume
        .extract_mesh()
        .vertices
        .iter()
        .map(|&v| v3(v))
        .filter(|p| p.z > 0.025 && p.z < cap - 0.006)
        .map(|p| radius - (p.x * p.x + p.y * p.y).sqrt())
        .collect()
}

fn bias_and_mean(errors: &[f64]) -> (f64, f64) {
    let n = errors.len() as f64;
    (
        errors.iter().sum::<f64>() / n,
        errors.iter().map(|e| e.abs()).sum::<f64>() / n,
    )
}

#[test]
fn tube_seen_from_inside_is_exact_with_point_to_plane() {
    let config = TsdfConfig {
        voxel_size_m: 0.0005,
        truncation_m: 0.005,
        ..TsdfConfig::default().exact_depth()
    };
    let errors = tube_errors(config);
    assert!(errors.len() > 3000, "{} vertices", errors.len());
    let (bias, mean) = bias_and_mean(&errors);
    let max = errors.iter().map(|e| e.abs()).fold(0.0, f64::max);
    // The wall is seen at grazing angles, where a pixel spans several voxels along the ray.
    // The tangent plane of each pixel gives the voxel's distance to the surface at its exact
    // sub-pixel position and at its true scale. Measured: bias 0.0001 mm, mean 0.0006 mm,
    // max 0.0022 mm.
    assert!(bias.abs() < 1e-6, "bias {bias} m");
    assert!(mean < 2e-6, "mean error {mean} m");
    assert!(max < 1e-5, "max error {max} m");

    // Control: the classic z-depth TSDF of the nearest pixel on the same frames errs by
    // half a pixel times the depth slope (measured: bias -0.0047 mm, mean 0.018 mm), so this
    // scene does tell the two apart.
    let (classic_bias, classic_mean) = bias_and_mean(&tube_errors(classic(config)));
    assert!(classic_mean > 5.0 * mean, "{classic_mean} vs {mean}");
    assert!(classic_mean > 1e-5, "classic mean {classic_mean} m");
    assert!(classic_bias < -2e-6, "classic bias {classic_bias} m");
}

/// The mesh of a thin 12 mm square plate at z = 30 mm in front of a wall at z = 50 mm, seen
/// from nine cameras 30 mm in front of the plate, at 0.5 mm voxels and 5 mm truncation.
fn plate_mesh(config: TsdfConfig) -> TriangleMesh {
    let camera = test_camera();
    let mut volume = TsdfVolume::new(config).expect("valid");
    for x in [-0.008, 0.0, 0.008] {
        for y in [-0.008, 0.0, 0.008] {
            let pose = crate::geometry::Pose::new(Vector3::new(x, y, 0.0), Vector3::zeros());
            let depth = plate_depth(&camera, &pose, 0.006, 0.03, 0.05);
            volume.integrate(&camera, &pose, &depth, None).expect("ok");
        }
    }
    volume.extract_mesh()
}

/// Vertices farther than `tolerance_m` from both the plate and the wall.
fn phantom_vertices(mesh: &TriangleMesh, tolerance_m: f64) -> usize {
    mesh.vertices
        .iter()
        .map(|&v| v3(v))
        .filter(|p| {
            let to_wall = (p.z - 0.05).abs();
            let outside = Vector3::new(
                (p.x.abs() - 0.006).max(0.0),
                (p.y.abs() - 0.006).max(0.0),
                0.0,
            );
            let to_plate = (outside + Vector3::new(0.0, 0.0, p.z - 0.03)).norm();
            to_wall.min(to_plate) > tolerance_m
        })
        .count()
}

#[test]
fn no_phantom_surface_behind_an_occluding_edge() {
    let config = TsdfConfig {
        voxel_size_m: 0.0005,
        truncation_m: 0.005,
        ..TsdfConfig::default().exact_depth()
    };
    // Behind the plate, the depth images say nothing: the space between plate and wall is
    // hidden from every camera. Voxels there that the band marks "inside" meet voxels seen
    // as free space by the rays passing the plate's rim, and marching cubes puts a surface
    // between them: a skirt hanging behind the rim.
    let mesh = plate_mesh(config);
    assert!(mesh.triangles.len() > 1000, "{}", mesh.triangles.len());
    let phantoms = phantom_vertices(&mesh, 0.001);
    // Control: with the whole truncation behind the surface the skirt reaches ~5 mm back.
    let classic_phantoms = phantom_vertices(&plate_mesh(classic(config)), 0.001);
    // Measured: 0 with the two-voxel band (also with 3 or 4 voxels), 380 with the classic
    // ten-voxel band (288 with 6 voxels).
    assert_eq!(phantoms, 0, "{phantoms} vertices off the surfaces");
    assert!(classic_phantoms > 100, "classic: {classic_phantoms}");
}
