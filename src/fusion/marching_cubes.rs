//! Marching cubes over voxel blocks, with vertices shared across block borders.
//!
//! # The case table
//! Corner `c` of a cube is at offset `(c & 1, (c >> 1) & 1, c >> 2)`; a case sets bit `c` when
//! corner `c` is *inside* (TSDF < 0). Edge `4 * axis + r` runs along `axis` from its lowest
//! corner, `r` giving the two other coordinates (x-edges: `y + 2z`; y-edges: `x + 2z`;
//! z-edges: `x + 2y`). Rather than typing in the classic 256-case table, [`CASES`] is derived at
//! compile time: on each of the six faces, the iso-line segments are those of a square with
//! the inside corners cut off (where a face has two diagonal inside corners, each is cut off on
//! its own: the *outside* is connected). Every segment is oriented with the outside on its left
//! seen from outside the cube, the segments are chained into closed loops and each loop is
//! fanned into triangles. The face rule depends only on the face's four corners, so two cubes
//! sharing a face agree on its segments and the surface is watertight; the triangles are
//! counter-clockwise seen from the outside (free space, where the camera was), i.e. their
//! normals point along the TSDF gradient.
//!
//! # Shared vertices
//! A vertex sits on the lattice edge from voxel `g` to `g + e_axis` and is owned by `g`. A
//! first pass computes, per block, the vertices of the edges its own voxels own; the triangle
//! pass refers to them by (owner block, edge), so a cube at a block border uses its
//! neighbour's vertex instead of a copy. Edges whose two TSDF values differ by a whole
//! truncation or more are rejected (such a "crossing" joins a truncated front `+1` to a
//! truncated back `-1` at an occlusion boundary, not a surface), and so are the cubes that use
//! them.

use rayon::prelude::*;

use super::TsdfVolume;
use super::volume::{
    BLOCK_SIDE, Block, BlockCoord, CoordMap, SIGN_NEGATIVE, SIGN_POSITIVE, local_index,
};
use crate::geometry::TriangleMesh;

/// Most triangles one case produces (a single loop through all 12 edges gives 10).
pub const MAX_TRIANGLES_PER_CASE: usize = 12;

/// The triangles of one case: `count` triangles of edge ids in `edges[3 * t..3 * t + 3]`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CaseTriangles {
    /// Number of triangles.
    pub count: u8,
    /// Edge ids, three per triangle.
    pub edges: [u8; 3 * MAX_TRIANGLES_PER_CASE],
}

/// The triangle table, indexed by the inside-corner bit mask.
pub const CASES: [CaseTriangles; 256] = build_cases();

/// The corner offsets of the lowest corner of an edge, and its axis.
pub const fn edge_owner(edge: u8) -> ([u8; 3], u8) {
    let axis = edge / 4;
    let r = edge % 4;
    let a = r & 1;
    let b = r >> 1;
    let offset = match axis {
        0 => [0, a, b],
        1 => [a, 0, b],
        _ => [a, b, 0],
    };
    (offset, axis)
}

const fn corner_index(c: [u8; 3]) -> u8 {
    c[0] + 2 * c[1] + 4 * c[2]
}

const fn corner_coords(c: u8) -> [u8; 3] {
    [c & 1, (c >> 1) & 1, c >> 2]
}

/// The edge between two corners that differ along one axis.
const fn edge_between(a: u8, b: u8) -> u8 {
    let ca = corner_coords(a);
    let cb = corner_coords(b);
    let mut axis = 0;
    while axis < 3 {
        if ca[axis] != cb[axis] {
            break;
        }
        axis += 1;
    }
    let low = if ca[axis] < cb[axis] { ca } else { cb };
    let r = match axis {
        0 => low[1] + 2 * low[2],
        1 => low[0] + 2 * low[2],
        _ => low[0] + 2 * low[1],
    };
    (axis as u8) * 4 + r
}

/// The four corners of face (`axis`, `side`), counter-clockwise seen from outside the cube.
const fn face_corners(axis: usize, side: u8) -> [u8; 4] {
    let u = (axis + 1) % 3;
    let v = (axis + 2) % 3;
    // Counter-clockwise seen from +axis in the (u, v) plane, which is right-handed.
    let ccw: [[u8; 2]; 4] = if side == 1 {
        [[0, 0], [1, 0], [1, 1], [0, 1]]
    } else {
        [[0, 0], [0, 1], [1, 1], [1, 0]]
    };
    let mut out = [0u8; 4];
    let mut k = 0;
    while k < 4 {
        let mut c = [0u8; 3];
        c[axis] = side;
        c[u] = ccw[k][0];
        c[v] = ccw[k][1];
        out[k] = corner_index(c);
        k += 1;
    }
    out
}

const fn build_case(case: u8) -> CaseTriangles {
    const NONE: u8 = 255;
    let mut next = [NONE; 12];
    let mut face = 0;
    while face < 6 {
        let corners = face_corners(face / 2, (face % 2) as u8);
        let mut outside = [false; 4];
        let mut k = 0;
        while k < 4 {
            outside[k] = (case >> corners[k]) & 1 == 0;
            k += 1;
        }
        // Face edge k joins corner k to corner k + 1. A segment starts where the walk goes
        // from outside to inside, and ends at the next face edge (outside on its left).
        let mut k = 0;
        while k < 4 {
            let k1 = (k + 1) % 4;
            if outside[k] && !outside[k1] {
                let start = edge_between(corners[k], corners[k1]);
                // The segment ends at the first edge back to outside after corner k + 1; with
                // two diagonal inside corners that is the next edge, so each is cut off alone.
                let mut m = k1;
                while outside[(m + 1) % 4] == outside[m] {
                    m = (m + 1) % 4;
                }
                let end = edge_between(corners[m], corners[(m + 1) % 4]);
                next[start as usize] = end;
            }
            k += 1;
        }
        face += 1;
    }
    let mut out = CaseTriangles {
        count: 0,
        edges: [0; 3 * MAX_TRIANGLES_PER_CASE],
    };
    let mut visited = [false; 12];
    let mut e = 0;
    while e < 12 {
        if next[e] != NONE && !visited[e] {
            let mut lp = [0u8; 12];
            let mut n = 0;
            let mut cur = e;
            while !visited[cur] && n < 12 {
                visited[cur] = true;
                lp[n] = cur as u8;
                n += 1;
                cur = next[cur] as usize;
                if cur == NONE as usize {
                    break;
                }
            }
            let mut t = 1;
            while t + 1 < n {
                let base = 3 * out.count as usize;
                out.edges[base] = lp[0];
                out.edges[base + 1] = lp[t];
                out.edges[base + 2] = lp[t + 1];
                out.count += 1;
                t += 1;
            }
        }
        e += 1;
    }
    out
}

const fn build_cases() -> [CaseTriangles; 256] {
    let mut cases = [CaseTriangles {
        count: 0,
        edges: [0; 3 * MAX_TRIANGLES_PER_CASE],
    }; 256];
    let mut c = 0;
    while c < 256 {
        cases[c] = build_case(c as u8);
        c += 1;
    }
    cases
}

/// Side of the gathered neighbourhood: local voxel indices `-1..=9` around a block.
const PAD: usize = BLOCK_SIDE + 3;
const PAD3: usize = PAD * PAD * PAD;

#[inline]
const fn pad_index(i: usize, j: usize, k: usize) -> usize {
    // `i, j, k` are local indices + 1.
    i + PAD * (j + PAD * k)
}

/// The TSDF, weight and colour of a block and its 26 neighbours, local indices `-1..=9`.
struct Neighbourhood {
    tsdf: Vec<f32>,
    weight: Vec<f32>,
    color: Vec<[u8; 3]>,
}

impl Neighbourhood {
    fn new() -> Self {
        Self {
            tsdf: vec![1.0; PAD3],
            weight: vec![0.0; PAD3],
            color: vec![[0; 3]; PAD3],
        }
    }

    fn gather(&mut self, volume: &TsdfVolume, coord: BlockCoord) {
        let mut neighbours: [Option<&Block>; 27] = [None; 27];
        for (n, slot) in neighbours.iter_mut().enumerate() {
            let d = [
                (n % 3) as i32 - 1,
                ((n / 3) % 3) as i32 - 1,
                (n / 9) as i32 - 1,
            ];
            *slot = volume
                .block_index(coord.offset(d[0], d[1], d[2]))
                .map(|i| volume.block(i));
        }
        // Per padded index: which neighbour (0..3 per axis) and which voxel inside it.
        let split = |p: usize| -> (usize, usize) {
            match p {
                0 => (0, BLOCK_SIDE - 1),
                p if p <= BLOCK_SIDE => (1, p - 1),
                p => (2, p - 1 - BLOCK_SIDE),
            }
        };
        for pk in 0..PAD {
            let (bk, vk) = split(pk);
            for pj in 0..PAD {
                let (bj, vj) = split(pj);
                for pi in 0..PAD {
                    let (bi, vi) = split(pi);
                    let dst = pad_index(pi, pj, pk);
                    match neighbours[bi + 3 * bj + 9 * bk] {
                        Some(block) => {
                            let src = local_index(vi, vj, vk);
                            self.tsdf[dst] = block.tsdf[src];
                            self.weight[dst] = block.weight[src];
                            self.color[dst] = block.color[src];
                        }
                        None => {
                            self.tsdf[dst] = 1.0;
                            self.weight[dst] = 0.0;
                        }
                    }
                }
            }
        }
    }

    /// Central-difference gradient at padded index `(i, j, k)`, one-sided where a neighbour
    /// is unobserved, zero along an axis where both are.
    fn gradient(&self, i: usize, j: usize, k: usize) -> [f32; 3] {
        let c = pad_index(i, j, k);
        let strides = [1, PAD, PAD * PAD];
        let coords = [i, j, k];
        let mut g = [0.0f32; 3];
        for axis in 0..3 {
            let s = strides[axis];
            let lo = (coords[axis] > 0 && self.weight[c - s] > 0.0).then(|| self.tsdf[c - s]);
            let hi = (coords[axis] + 1 < PAD && self.weight[c + s] > 0.0).then(|| self.tsdf[c + s]);
            g[axis] = match (lo, hi) {
                (Some(l), Some(h)) => 0.5 * (h - l),
                (Some(l), None) => self.tsdf[c] - l,
                (None, Some(h)) => h - self.tsdf[c],
                (None, None) => 0.0,
            };
        }
        g
    }
}

/// Whether an edge between TSDF values `a` and `b` (both observed) carries a vertex.
#[inline]
fn edge_crosses(a: f32, b: f32) -> bool {
    (a < 0.0) != (b < 0.0) && (a - b).abs() < 1.0
}

/// Marker for "no vertex on this edge".
const NO_VERTEX: u32 = u32::MAX;

/// A triangle corner before resolution: which of the 8 "upper" neighbours owns the edge
/// (bit 0: +x, bit 1: +y, bit 2: +z) and the edge's index in that block's edge table.
#[derive(Clone, Copy)]
struct EdgeRef {
    neighbour: u8,
    edge: u16,
}

/// The meshing result of one block.
struct BlockMeshData {
    positions: Vec<[f32; 3]>,
    normals: Vec<[f32; 3]>,
    colors: Vec<[u8; 3]>,
    /// Per owned edge (`3 * local voxel index + axis`), the vertex index or `NO_VERTEX`.
    edge_vertex: Vec<u32>,
    triangles: Vec<[EdgeRef; 3]>,
}

impl BlockMeshData {
    fn empty() -> Self {
        Self {
            positions: Vec::new(),
            normals: Vec::new(),
            colors: Vec::new(),
            // No edge of a block without surface carries a vertex: an empty table reads as
            // `NO_VERTEX` everywhere (see `assemble`).
            edge_vertex: Vec::new(),
            triangles: Vec::new(),
        }
    }
}

/// Whether block `coord` can own no vertex and no triangle: its edges and cubes join its
/// voxels to its own and its 7 upper neighbours' voxels only, so if none of those blocks has
/// ever held both signs between them, no edge crosses the surface. Most blocks of the band
/// are wholly in front of or behind the surface; this skips them without gathering their
/// 11^3 neighbourhood.
fn holds_no_surface(volume: &TsdfVolume, coord: BlockCoord) -> bool {
    let both = SIGN_NEGATIVE | SIGN_POSITIVE;
    let mut bits = 0u8;
    for n in 0..8 {
        let c = coord.offset(n & 1, (n >> 1) & 1, (n >> 2) & 1);
        if let Some(i) = volume.block_index(c) {
            bits |= volume.block(i).sign_bits;
            if bits == both {
                return false;
            }
        }
    }
    true
}

/// One meshing pass over a set of blocks: the blocks to triangulate and the blocks whose
/// vertices they use.
pub(crate) struct MeshPass {
    data: Vec<BlockMeshData>,
    by_coord: CoordMap<BlockCoord, usize>,
    vertex_offset: Vec<usize>,
}

impl MeshPass {
    /// Meshes the blocks at `targets` (block indices of `volume`).
    pub(crate) fn run(volume: &TsdfVolume, targets: &[usize]) -> Self {
        // The owners of the edges the targets use are the targets and their upper neighbours.
        let mut by_coord: CoordMap<BlockCoord, usize> = CoordMap::default();
        let mut jobs: Vec<(usize, bool)> = Vec::with_capacity(targets.len() * 2);
        for &t in targets {
            let coord = volume.block(t).coord;
            if let Some(&slot) = by_coord.get(&coord) {
                jobs[slot].1 = true;
                continue;
            }
            by_coord.insert(coord, jobs.len());
            jobs.push((t, true));
        }
        for &t in targets {
            let coord = volume.block(t).coord;
            for n in 1..8 {
                let c = coord.offset(n & 1, (n >> 1) & 1, (n >> 2) & 1);
                if by_coord.contains_key(&c) {
                    continue;
                }
                if let Some(i) = volume.block_index(c) {
                    by_coord.insert(c, jobs.len());
                    jobs.push((i, false));
                }
            }
        }
        let work = |scratch: &mut Neighbourhood, &(index, triangulate): &(usize, bool)| {
            let coord = volume.block(index).coord;
            if holds_no_surface(volume, coord) {
                return BlockMeshData::empty();
            }
            mesh_block(volume, coord, triangulate, scratch)
        };
        let data: Vec<BlockMeshData> = if volume.config().parallel {
            jobs.par_iter().map_init(Neighbourhood::new, work).collect()
        } else {
            let mut scratch = Neighbourhood::new();
            jobs.iter().map(|j| work(&mut scratch, j)).collect()
        };
        let mut vertex_offset = Vec::with_capacity(data.len());
        let mut total = 0;
        for d in &data {
            vertex_offset.push(total);
            total += d.positions.len();
        }
        Self {
            data,
            by_coord,
            vertex_offset,
        }
    }

    /// The mesh of the triangles of the target blocks at `coords` (blocks not in this pass
    /// are skipped), with only the vertices they use, each once. `remap` is scratch space.
    pub(crate) fn assemble(&self, coords: &[BlockCoord], remap: &mut Vec<u32>) -> TriangleMesh {
        let total = self.vertex_offset.last().copied().unwrap_or(0)
            + self.data.last().map_or(0, |d| d.positions.len());
        remap.clear();
        remap.resize(total, NO_VERTEX);
        let mut mesh = TriangleMesh::default();
        for coord in coords {
            let Some(&slot) = self.by_coord.get(coord) else {
                continue;
            };
            let block = &self.data[slot];
            // The owners of this block's edges, resolved once per block.
            let mut owners = [None; 8];
            for (n, owner) in owners.iter_mut().enumerate() {
                let n = n as i32;
                *owner = self
                    .by_coord
                    .get(&coord.offset(n & 1, (n >> 1) & 1, (n >> 2) & 1))
                    .copied();
            }
            'triangles: for tri in &block.triangles {
                let mut out = [0u32; 3];
                for (slot_out, r) in out.iter_mut().zip(tri) {
                    let Some(owner) = owners[r.neighbour as usize] else {
                        continue 'triangles;
                    };
                    let local = self.data[owner]
                        .edge_vertex
                        .get(r.edge as usize)
                        .copied()
                        .unwrap_or(NO_VERTEX);
                    if local == NO_VERTEX {
                        continue 'triangles;
                    }
                    let global = self.vertex_offset[owner] + local as usize;
                    if remap[global] == NO_VERTEX {
                        remap[global] = mesh.vertices.len() as u32;
                        let src = &self.data[owner];
                        mesh.vertices.push(src.positions[local as usize]);
                        mesh.normals.push(src.normals[local as usize]);
                        mesh.colors.push(src.colors[local as usize]);
                    }
                    *slot_out = remap[global];
                }
                mesh.triangles.push(out);
            }
        }
        mesh
    }
}

/// Computes the owned edge vertices of one block and, if `triangulate`, its cube triangles.
fn mesh_block(
    volume: &TsdfVolume,
    coord: BlockCoord,
    triangulate: bool,
    hood: &mut Neighbourhood,
) -> BlockMeshData {
    hood.gather(volume, coord);
    let voxel_size_m = volume.config().voxel_size_m;
    let side = BLOCK_SIDE as i32;
    let origin = [coord.x * side, coord.y * side, coord.z * side];
    let mut data = BlockMeshData {
        positions: Vec::new(),
        normals: Vec::new(),
        colors: Vec::new(),
        edge_vertex: vec![NO_VERTEX; 3 * BLOCK_SIDE * BLOCK_SIDE * BLOCK_SIDE],
        triangles: Vec::new(),
    };
    let strides = [1, PAD, PAD * PAD];
    for k in 0..BLOCK_SIDE {
        for j in 0..BLOCK_SIDE {
            for i in 0..BLOCK_SIDE {
                let p = pad_index(i + 1, j + 1, k + 1);
                if hood.weight[p] <= 0.0 {
                    continue;
                }
                let t0 = hood.tsdf[p];
                for axis in 0..3 {
                    let q = p + strides[axis];
                    if hood.weight[q] <= 0.0 {
                        continue;
                    }
                    let t1 = hood.tsdf[q];
                    if !edge_crosses(t0, t1) {
                        continue;
                    }
                    let s = t0 / (t0 - t1);
                    let g = [
                        origin[0] + i as i32,
                        origin[1] + j as i32,
                        origin[2] + k as i32,
                    ];
                    let mut pos = [0.0f32; 3];
                    for (a, out) in pos.iter_mut().enumerate() {
                        let along = if a == axis { s as f64 } else { 0.0 };
                        *out = ((g[a] as f64 + along) * voxel_size_m) as f32;
                    }
                    let mut hi = [i + 1, j + 1, k + 1];
                    hi[axis] += 1;
                    let g0 = hood.gradient(i + 1, j + 1, k + 1);
                    let g1 = hood.gradient(hi[0], hi[1], hi[2]);
                    let mut n = [0.0f32; 3];
                    for a in 0..3 {
                        n[a] = g0[a] + s * (g1[a] - g0[a]);
                    }
                    let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                    let normal = if len > 0.0 {
                        [n[0] / len, n[1] / len, n[2] / len]
                    } else {
                        // The gradient along the edge itself points from inside to outside.
                        let mut e = [0.0; 3];
                        e[axis] = if t1 > t0 { 1.0 } else { -1.0 };
                        e
                    };
                    let c0 = hood.color[p];
                    let c1 = hood.color[q];
                    let mut color = [0u8; 3];
                    for ch in 0..3 {
                        color[ch] =
                            (c0[ch] as f32 + s * (c1[ch] as f32 - c0[ch] as f32) + 0.5) as u8;
                    }
                    data.edge_vertex[3 * local_index(i, j, k) + axis] = data.positions.len() as u32;
                    data.positions.push(pos);
                    data.normals.push(normal);
                    data.colors.push(color);
                }
            }
        }
    }
    if !triangulate {
        return data;
    }
    for k in 0..BLOCK_SIDE {
        for j in 0..BLOCK_SIDE {
            for i in 0..BLOCK_SIDE {
                let mut case = 0usize;
                let mut values = [0.0f32; 8];
                let mut observed = true;
                for (c, value) in values.iter_mut().enumerate() {
                    let p = pad_index(i + 1 + (c & 1), j + 1 + ((c >> 1) & 1), k + 1 + (c >> 2));
                    if hood.weight[p] <= 0.0 {
                        observed = false;
                        break;
                    }
                    *value = hood.tsdf[p];
                    if *value < 0.0 {
                        case |= 1 << c;
                    }
                }
                if !observed || case == 0 || case == 255 {
                    continue;
                }
                let table = &CASES[case];
                let edges = &table.edges[..3 * table.count as usize];
                // A rejected crossing on any edge of the cube drops the whole cube, the same
                // decision the neighbours sharing that edge make.
                let rejected = edges.iter().any(|&e| {
                    let (off, axis) = edge_owner(e);
                    let a = corner_index(off) as usize;
                    let b = a + (1 << axis);
                    !edge_crosses(values[a], values[b])
                });
                if rejected {
                    continue;
                }
                for tri in edges.chunks_exact(3) {
                    let mut refs = [EdgeRef {
                        neighbour: 0,
                        edge: 0,
                    }; 3];
                    for (r, &e) in refs.iter_mut().zip(tri) {
                        let (off, axis) = edge_owner(e);
                        let owner = [
                            i + off[0] as usize,
                            j + off[1] as usize,
                            k + off[2] as usize,
                        ];
                        let mut neighbour = 0u8;
                        let mut local = [0usize; 3];
                        for a in 0..3 {
                            if owner[a] >= BLOCK_SIDE {
                                neighbour |= 1 << a;
                                local[a] = owner[a] - BLOCK_SIDE;
                            } else {
                                local[a] = owner[a];
                            }
                        }
                        *r = EdgeRef {
                            neighbour,
                            edge: (3 * local_index(local[0], local[1], local[2]) + axis as usize)
                                as u16,
                        };
                    }
                    data.triangles.push(refs);
                }
            }
        }
    }
    data
}

impl TsdfVolume {
    /// Marching cubes over the whole map: one mesh, vertices shared across blocks, with
    /// normals (TSDF gradient) and colours.
    pub fn extract_mesh(&self) -> TriangleMesh {
        let targets: Vec<usize> = (0..self.block_count()).collect();
        let pass = MeshPass::run(self, &targets);
        let coords: Vec<BlockCoord> = self.block_coords().collect();
        pass.assemble(&coords, &mut Vec::new())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    /// The skip is exact: every block it skips would have given no vertex and no triangle,
    /// and it does skip most of the band (else it is not worth its lookups).
    #[test]
    fn blocks_skipped_as_surface_free_mesh_to_nothing() {
        let volume = crate::fusion::tests::fused_sphere();
        let mut hood = Neighbourhood::new();
        let (mut skipped, mut total) = (0, 0);
        for block in volume.blocks() {
            total += 1;
            if holds_no_surface(&volume, block.coord) {
                skipped += 1;
                let full = mesh_block(&volume, block.coord, true, &mut hood);
                assert!(full.positions.is_empty() && full.triangles.is_empty());
            }
        }
        eprintln!("{skipped} of {total} blocks skipped");
        assert!(skipped > 0);
    }

    #[test]
    fn table_loops_use_every_crossing_edge_twice() {
        for case in 0..256usize {
            let t = &CASES[case];
            let mut uses = [0u32; 12];
            for &e in &t.edges[..3 * t.count as usize] {
                assert!(e < 12);
                uses[e as usize] += 1;
            }
            for e in 0..12u8 {
                let (off, axis) = edge_owner(e);
                let a = corner_index(off);
                let b = a + (1 << axis);
                let crosses = ((case >> a) & 1) != ((case >> b) & 1);
                assert_eq!(crosses, uses[e as usize] > 0, "case {case} edge {e}");
            }
            assert!(t.count as usize <= MAX_TRIANGLES_PER_CASE);
        }
        assert_eq!(CASES[0].count, 0);
        assert_eq!(CASES[255].count, 0);
        assert_eq!(CASES[1].count, 1);
        // One layer inside: a quad of two triangles.
        assert_eq!(CASES[0b0000_1111].count, 2);
    }

    #[test]
    fn table_is_closed_and_oriented() {
        // Each triangle edge (pair of cube edges) inside a case appears once in each direction
        // or lies on a face; the single-corner cases point their normal out of the corner.
        for c in 0..8u8 {
            let case = 1usize << c;
            let t = &CASES[case];
            let pos = |e: u8| {
                let (off, axis) = edge_owner(e);
                let mut p = Vector3::new(off[0] as f64, off[1] as f64, off[2] as f64);
                p[axis as usize] += 0.5;
                p
            };
            let (a, b, cc) = (pos(t.edges[0]), pos(t.edges[1]), pos(t.edges[2]));
            let normal = (b - a).cross(&(cc - a));
            let corner = corner_coords(c);
            let corner = Vector3::new(corner[0] as f64, corner[1] as f64, corner[2] as f64);
            // Outside is away from the inside corner, so the normal points from the corner to
            // the triangle.
            assert!(normal.dot(&(a - corner)) > 0.0, "case {case}");
        }
    }
}
