//! Mesh chunks: the map's mesh cut into regions of blocks, re-meshed only when they change.
//!
//! A chunk is a cube of `chunk_size_blocks^3` blocks. Its mesh holds the triangles of the
//! cubes owned by its voxels, with its own copies of the vertices it uses (so it can be drawn
//! alone); a vertex on a chunk border is computed from the same voxels in both chunks and is
//! bit-for-bit the same. A triangle in block `B` uses voxels of `B` and its upper neighbours,
//! and its normals use one more voxel on every side, so a change in block `B` can alter the
//! triangles of the blocks `B + {-1, 0, 1}^3`: those blocks' chunks are re-meshed.

use super::marching_cubes::MeshPass;
use super::volume::{BlockCoord, CoordMap};
use super::{FusionError, TsdfVolume};
use crate::geometry::TriangleMesh;

/// Integer coordinate of a chunk: it holds the blocks `size * id + [0, size)^3`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ChunkId {
    /// Chunk index along x.
    pub x: i32,
    /// Chunk index along y.
    pub y: i32,
    /// Chunk index along z.
    pub z: i32,
}

impl ChunkId {
    /// The id packed into one integer, 21 bits per axis (two's complement), for wire formats.
    pub fn packed(&self) -> u64 {
        let f = |v: i32| (v as u64) & 0x1F_FFFF;
        f(self.x) | (f(self.y) << 21) | (f(self.z) << 42)
    }
}

/// One re-meshed chunk.
#[derive(Debug, Clone, PartialEq)]
pub struct MeshChunk {
    /// Which region.
    pub id: ChunkId,
    /// Increases by one every time this chunk is re-meshed (starts at 1).
    pub version: u64,
    /// The chunk's mesh in the world frame; empty when the surface left the chunk.
    pub mesh: TriangleMesh,
}

/// Tracks which chunks changed since the last call and re-meshes them.
#[derive(Debug, Clone)]
pub struct ChunkMesher {
    chunk_size_blocks: i32,
    last_generation: u64,
    versions: CoordMap<ChunkId, u64>,
    remap: Vec<u32>,
}

impl ChunkMesher {
    /// A mesher with chunks of `chunk_size_blocks^3` blocks (4 gives 32 voxels per side).
    pub fn new(chunk_size_blocks: u32) -> Result<Self, FusionError> {
        if chunk_size_blocks == 0 || chunk_size_blocks > 1024 {
            return Err(FusionError::InvalidChunkSize {
                got: chunk_size_blocks,
            });
        }
        Ok(Self {
            chunk_size_blocks: chunk_size_blocks as i32,
            last_generation: 0,
            versions: CoordMap::default(),
            remap: Vec::new(),
        })
    }

    /// The chunk holding a block.
    pub fn chunk_of(&self, block: BlockCoord) -> ChunkId {
        let s = self.chunk_size_blocks;
        ChunkId {
            x: block.x.div_euclid(s),
            y: block.y.div_euclid(s),
            z: block.z.div_euclid(s),
        }
    }

    /// The chunks whose mesh may have changed since the last [`Self::update`].
    pub fn dirty_chunks(&self, volume: &TsdfVolume) -> Vec<ChunkId> {
        let mut dirty: CoordMap<ChunkId, ()> = CoordMap::default();
        let changed = volume.blocks_modified_since(self.last_generation);
        for coord in changed.chain(volume.blocks_freed_since(self.last_generation)) {
            for n in 0..27 {
                let d = [n % 3 - 1, (n / 3) % 3 - 1, n / 9 - 1];
                dirty.insert(self.chunk_of(coord.offset(d[0], d[1], d[2])), ());
            }
        }
        let mut ids: Vec<ChunkId> = dirty.into_keys().collect();
        ids.sort_unstable();
        ids
    }

    /// Re-meshes every chunk changed since the last call (all of them on the first call, or
    /// after a volume is loaded) and returns them with bumped versions, sorted by id. Chunks
    /// that hold no blocks are returned only if they were published before (with an empty
    /// mesh, so that a viewer drops them).
    pub fn update(&mut self, volume: &TsdfVolume) -> Vec<MeshChunk> {
        let dirty = self.dirty_chunks(volume);
        self.last_generation = volume.generation();
        let s = self.chunk_size_blocks;
        let mut groups: Vec<(ChunkId, Vec<BlockCoord>)> = Vec::with_capacity(dirty.len());
        let mut targets = Vec::new();
        for id in dirty {
            let mut coords = Vec::new();
            for z in 0..s {
                for y in 0..s {
                    for x in 0..s {
                        let c = BlockCoord::new(id.x * s + x, id.y * s + y, id.z * s + z);
                        if let Some(i) = volume.block_index(c) {
                            coords.push(c);
                            targets.push(i);
                        }
                    }
                }
            }
            if coords.is_empty() && !self.versions.contains_key(&id) {
                continue;
            }
            groups.push((id, coords));
        }
        // One parallel pass over all the blocks of all dirty chunks, then one mesh per chunk.
        let pass = MeshPass::run(volume, &targets);
        let mut out = Vec::with_capacity(groups.len());
        for (id, coords) in groups {
            let mesh = pass.assemble(&coords, &mut self.remap);
            let version = self.versions.entry(id).or_insert(0);
            *version += 1;
            out.push(MeshChunk {
                id,
                version: *version,
                mesh,
            });
        }
        out
    }

    /// Forgets what was published: the next [`Self::update`] re-meshes every chunk.
    pub fn reset(&mut self) {
        self.last_generation = 0;
    }

    /// For a volume that is being replaced by a new one: an empty chunk (version bumped) for
    /// every chunk id published so far, so viewers drop the old map, and a full re-mesh at
    /// the next [`Self::update`]. Versions keep increasing, so the new map's chunks always
    /// supersede the deletions.
    pub fn clear_published(&mut self) -> Vec<MeshChunk> {
        let mut out: Vec<MeshChunk> = self
            .versions
            .iter_mut()
            .map(|(id, v)| {
                *v += 1;
                MeshChunk {
                    id: *id,
                    version: *v,
                    mesh: TriangleMesh::default(),
                }
            })
            .collect();
        out.sort_by_key(|c| c.id);
        self.last_generation = 0;
        out
    }
}

/// Concatenates chunk meshes into one (vertices on chunk borders stay duplicated).
pub fn merge_chunks<'a>(chunks: impl IntoIterator<Item = &'a MeshChunk>) -> TriangleMesh {
    let mut mesh = TriangleMesh::default();
    for chunk in chunks {
        let base = mesh.vertices.len() as u32;
        mesh.vertices.extend_from_slice(&chunk.mesh.vertices);
        mesh.normals.extend_from_slice(&chunk.mesh.normals);
        mesh.colors.extend_from_slice(&chunk.mesh.colors);
        mesh.triangles.extend(
            chunk
                .mesh
                .triangles
                .iter()
                .map(|t| [t[0] + base, t[1] + base, t[2] + base]),
        );
    }
    mesh
}
