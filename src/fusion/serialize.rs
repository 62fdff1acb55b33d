//! Saving and loading a whole TSDF map as bytes.
//!
//! Layout (all little endian):
//!
//! | bytes | content |
//! |---|---|
//! | 8 | magic `EDAMTSDF` |
//! | 4 | format version (`u32`, [`FORMAT_VERSION`]) |
//! | 8 + 8 + 8 + 8 + 4 + 1 + 8 | `voxel_size_m`, `truncation_m`, `min_depth_m`, `max_depth_m` (`f64`), `max_weight` (`f32`), SDF mode (`u8`: 0 along z, 1 along the ray, 2 point to plane), `behind_band_voxels`, `depth_noise_rel` (`f64`) |
//! | 8 | generation (`u64`) |
//! | 8 | block count `n` (`u64`) |
//! | `n` x 6160 | per block: coordinate (3 `i32`), modified generation (`u64`), 512 TSDF `f32`, 512 weight `f32`, 512 RGB |
//! | 8 | FNV-1a 64 checksum of everything before it |
//!
//! The reader checks the magic, the version, the exact length implied by the block count, the
//! checksum and the values (finite, weights non-negative, no duplicate block) before building
//! anything, so a bad file is refused whole.

use std::sync::Arc;

use rayon::prelude::*;
use thiserror::Error;

use super::config::{SdfMode, TsdfConfig};
use super::volume::{BLOCK_SIDE, Block, BlockCoord, FrozenVolume, VOXELS_PER_BLOCK};
use super::{FusionError, TsdfVolume};

/// First bytes of a serialised map.
pub const MAGIC: &[u8; 8] = b"EDAMTSDF";
/// The format version written and the only one read.
pub const FORMAT_VERSION: u32 = 2;

const HEADER_BYTES: usize = 8 + 4 + 8 * 4 + 4 + 1 + 8 + 8 + 8 + 8;
const BLOCK_BYTES: usize = 3 * 4 + 8 + VOXELS_PER_BLOCK * (4 + 4 + 3);
const CHECKSUM_BYTES: usize = 8;

/// Why map bytes were refused.
#[derive(Debug, Error, PartialEq, Eq)]
pub enum MapFormatError {
    /// The bytes do not start with [`MAGIC`].
    #[error("not an edam TSDF map (expected the magic bytes \"EDAMTSDF\")")]
    BadMagic,
    /// Another format version.
    #[error("map format version {found}, this build reads version {supported}")]
    UnsupportedVersion {
        /// Version in the bytes.
        found: u32,
        /// Version this build reads.
        supported: u32,
    },
    /// Fewer or more bytes than the header announces (a truncated or padded file).
    #[error("map is {got} bytes, its header announces {expected} (truncated or corrupt)")]
    Length {
        /// Bytes announced by the header.
        expected: u64,
        /// Bytes present.
        got: u64,
    },
    /// The checksum does not match the content.
    #[error("map checksum mismatch (stored {stored:#018x}, computed {computed:#018x}): corrupt")]
    Checksum {
        /// Stored checksum.
        stored: u64,
        /// Checksum of the bytes.
        computed: u64,
    },
    /// A value is out of range.
    #[error("map content invalid: {reason}")]
    Content {
        /// What is wrong.
        reason: String,
    },
}

/// FNV-1a, 64 bits: enough to catch corruption (not an adversary).
fn fnv1a64(bytes: &[u8]) -> u64 {
    fnv1a64_continue(FNV_OFFSET, bytes)
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

/// FNV-1a from state `h` over `bytes` (so that a checksum can be taken piece by piece).
fn fnv1a64_continue(mut h: u64, bytes: &[u8]) -> u64 {
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// Blocks serialised per piece by [`FrozenVolume::write_sealed`] (64 blocks, 362 kB).
const PIECE_BLOCKS: usize = 64;

/// A little-endian reader over a byte slice whose length was checked beforehand.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take<const N: usize>(&mut self) -> [u8; N] {
        let mut out = [0u8; N];
        out.copy_from_slice(&self.bytes[self.at..self.at + N]);
        self.at += N;
        out
    }
    fn u32(&mut self) -> u32 {
        u32::from_le_bytes(self.take())
    }
    fn i32(&mut self) -> i32 {
        i32::from_le_bytes(self.take())
    }
    fn u64(&mut self) -> u64 {
        u64::from_le_bytes(self.take())
    }
    fn f32(&mut self) -> f32 {
        f32::from_le_bytes(self.take())
    }
    fn f64(&mut self) -> f64 {
        f64::from_le_bytes(self.take())
    }
}

/// A map's bytes before the closing checksum, which [`Self::seal`] appends.
///
/// Copying a large map is a few memory-speed passes, but FNV-1a is a byte-serial chain (about
/// a third of a second for a 265 MB map here): the fusion node copies the map on its loop and
/// seals it on the thread that writes the file.
#[derive(Debug)]
pub struct UnsealedMap {
    bytes: Vec<u8>,
    /// Where the map starts in `bytes` (after the caller's prefix); the checksum covers the map.
    start: usize,
}

impl UnsealedMap {
    /// Appends the checksum: the result is the caller's prefix followed by exactly
    /// [`TsdfVolume::to_bytes`].
    pub fn seal(mut self) -> Vec<u8> {
        let checksum = fnv1a64(&self.bytes[self.start..]);
        self.bytes.extend_from_slice(&checksum.to_le_bytes());
        self.bytes
    }

    /// Bytes so far (prefix and map, no checksum).
    pub fn len(&self) -> usize {
        self.bytes.len()
    }

    /// Whether there are no bytes at all (never, once a map was written).
    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }
}

/// One block's bytes at fixed offsets into `dst` (exactly [`BLOCK_BYTES`] long).
fn write_block(dst: &mut [u8], block: &Block) {
    let (head, rest) = dst.split_at_mut(3 * 4 + 8);
    for (d, v) in head[..12]
        .chunks_exact_mut(4)
        .zip([block.coord.x, block.coord.y, block.coord.z])
    {
        d.copy_from_slice(&v.to_le_bytes());
    }
    head[12..].copy_from_slice(&block.modified_generation.to_le_bytes());
    let (tsdf, rest) = rest.split_at_mut(4 * VOXELS_PER_BLOCK);
    for (d, t) in tsdf.chunks_exact_mut(4).zip(&block.tsdf) {
        d.copy_from_slice(&t.to_le_bytes());
    }
    let (weight, color) = rest.split_at_mut(4 * VOXELS_PER_BLOCK);
    for (d, w) in weight.chunks_exact_mut(4).zip(&block.weight) {
        d.copy_from_slice(&w.to_le_bytes());
    }
    for (d, rgb) in color.chunks_exact_mut(3).zip(&block.color) {
        d.copy_from_slice(rgb);
    }
}

/// The bytes of a map with this configuration, generation and blocks, after `prefix`.
fn unsealed_bytes(
    c: &TsdfConfig,
    generation: u64,
    blocks: &[Arc<Block>],
    prefix: Vec<u8>,
) -> UnsealedMap {
    let start = prefix.len();
    let mut out = prefix;
    out.reserve(HEADER_BYTES + blocks.len() * BLOCK_BYTES + CHECKSUM_BYTES);
    write_header(c, generation, blocks.len(), &mut out);
    let body = out.len();
    out.resize(body + blocks.len() * BLOCK_BYTES, 0);
    let dst = &mut out[body..];
    if c.parallel {
        dst.par_chunks_exact_mut(BLOCK_BYTES)
            .zip(blocks.par_iter())
            .for_each(|(d, block)| write_block(d, block));
    } else {
        dst.chunks_exact_mut(BLOCK_BYTES)
            .zip(blocks)
            .for_each(|(d, block)| write_block(d, block));
    }
    UnsealedMap { bytes: out, start }
}

/// The map header (magic, version, configuration, generation, block count) appended to `out`.
fn write_header(c: &TsdfConfig, generation: u64, block_count: usize, out: &mut Vec<u8>) {
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
    for v in [c.voxel_size_m, c.truncation_m, c.min_depth_m, c.max_depth_m] {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out.extend_from_slice(&c.max_weight.to_le_bytes());
    out.push(match c.sdf_mode {
        SdfMode::AlongZ => 0,
        SdfMode::AlongRay => 1,
        SdfMode::PointToPlane => 2,
    });
    out.extend_from_slice(&c.behind_band_voxels.to_le_bytes());
    out.extend_from_slice(&c.depth_noise_rel.to_le_bytes());
    out.extend_from_slice(&generation.to_le_bytes());
    out.extend_from_slice(&(block_count as u64).to_le_bytes());
}

impl FrozenVolume {
    /// The frozen map's bytes after `prefix`, exactly what [`TsdfVolume::to_unsealed_bytes`]
    /// gave at the moment it was frozen.
    pub fn to_unsealed_bytes(&self, prefix: Vec<u8>) -> UnsealedMap {
        unsealed_bytes(&self.config, self.generation, &self.blocks, prefix)
    }

    /// `prefix`, the frozen map and its checksum into `out`: the bytes of
    /// `to_unsealed_bytes(prefix).seal()`, serialised 64 blocks at a time. So a
    /// snapshot needs a 362 kB buffer rather than a copy of the whole map in memory (170 MB
    /// at 30 000 blocks), and the file is written as it is serialised.
    pub fn write_sealed<W: std::io::Write + ?Sized>(
        &self,
        prefix: &[u8],
        out: &mut W,
    ) -> std::io::Result<()> {
        self.write_sealed_in_pieces(prefix, out, PIECE_BLOCKS)
    }

    fn write_sealed_in_pieces<W: std::io::Write + ?Sized>(
        &self,
        prefix: &[u8],
        out: &mut W,
        piece_blocks: usize,
    ) -> std::io::Result<()> {
        out.write_all(prefix)?;
        let mut header = Vec::with_capacity(HEADER_BYTES);
        write_header(
            &self.config,
            self.generation,
            self.blocks.len(),
            &mut header,
        );
        out.write_all(&header)?;
        let mut h = fnv1a64_continue(FNV_OFFSET, &header);
        let mut piece = vec![0u8; piece_blocks.min(self.blocks.len()) * BLOCK_BYTES];
        for blocks in self.blocks.chunks(piece_blocks) {
            let piece = &mut piece[..blocks.len() * BLOCK_BYTES];
            for (d, block) in piece.chunks_exact_mut(BLOCK_BYTES).zip(blocks) {
                write_block(d, block);
            }
            h = fnv1a64_continue(h, piece);
            out.write_all(piece)?;
        }
        out.write_all(&h.to_le_bytes())
    }
}

impl TsdfVolume {
    /// The whole map (configuration, generation and every block) as bytes; see the
    /// [`serialize`](super::serialize) module for the layout.
    pub fn to_bytes(&self) -> Vec<u8> {
        self.to_unsealed_bytes(Vec::new()).seal()
    }

    /// The map's bytes appended to `prefix`, without the checksum ([`UnsealedMap::seal`]).
    /// Blocks are written in parallel when the volume's configuration says `parallel`.
    pub fn to_unsealed_bytes(&self, prefix: Vec<u8>) -> UnsealedMap {
        unsealed_bytes(self.config(), self.generation(), self.blocks(), prefix)
    }

    /// Rebuilds a map from [`Self::to_bytes`] output. `parallel` is not stored (it is a
    /// property of the process, not of the map) and is taken from the argument; the
    /// allocation stride takes its default.
    pub fn from_bytes(bytes: &[u8], parallel: bool) -> Result<Self, FusionError> {
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            return Err(MapFormatError::BadMagic.into());
        }
        if bytes.len() < HEADER_BYTES + CHECKSUM_BYTES {
            return Err(MapFormatError::Length {
                expected: (HEADER_BYTES + CHECKSUM_BYTES) as u64,
                got: bytes.len() as u64,
            }
            .into());
        }
        let mut r = Reader { bytes, at: 8 };
        let version = r.u32();
        if version != FORMAT_VERSION {
            return Err(MapFormatError::UnsupportedVersion {
                found: version,
                supported: FORMAT_VERSION,
            }
            .into());
        }
        let voxel_size_m = r.f64();
        let truncation_m = r.f64();
        let min_depth_m = r.f64();
        let max_depth_m = r.f64();
        let max_weight = r.f32();
        let sdf_mode = match r.take::<1>()[0] {
            0 => SdfMode::AlongZ,
            1 => SdfMode::AlongRay,
            2 => SdfMode::PointToPlane,
            other => {
                return Err(MapFormatError::Content {
                    reason: format!("SDF mode {other}, expected 0, 1 or 2"),
                }
                .into());
            }
        };
        let behind_band_voxels = r.f64();
        let depth_noise_rel = r.f64();
        let generation = r.u64();
        let count = r.u64();
        let expected =
            (count as u128) * BLOCK_BYTES as u128 + (HEADER_BYTES + CHECKSUM_BYTES) as u128;
        if expected != bytes.len() as u128 {
            return Err(MapFormatError::Length {
                expected: expected.min(u64::MAX as u128) as u64,
                got: bytes.len() as u64,
            }
            .into());
        }
        let body = &bytes[..bytes.len() - CHECKSUM_BYTES];
        let stored = u64::from_le_bytes(
            bytes[bytes.len() - CHECKSUM_BYTES..]
                .try_into()
                .map_err(|_| MapFormatError::BadMagic)?,
        );
        let computed = fnv1a64(body);
        if stored != computed {
            return Err(MapFormatError::Checksum { stored, computed }.into());
        }
        let config = TsdfConfig {
            voxel_size_m,
            truncation_m,
            min_depth_m,
            max_depth_m,
            max_weight,
            sdf_mode,
            behind_band_voxels,
            depth_noise_rel,
            parallel,
            ..TsdfConfig::default()
        };
        config.validate()?;
        let count = count as usize;
        let mut blocks = Vec::with_capacity(count);
        let mut seen = std::collections::HashSet::with_capacity(count);
        for b in 0..count {
            let coord = BlockCoord::new(r.i32(), r.i32(), r.i32());
            if !seen.insert(coord) {
                return Err(MapFormatError::Content {
                    reason: format!("block {coord:?} appears twice"),
                }
                .into());
            }
            let mut block = Block::new(coord);
            block.modified_generation = r.u64();
            for t in block.tsdf.iter_mut() {
                *t = r.f32();
            }
            for w in block.weight.iter_mut() {
                *w = r.f32();
            }
            for rgb in block.color.iter_mut() {
                *rgb = r.take();
            }
            let bad_tsdf = block
                .tsdf
                .iter()
                .any(|t| !(t.is_finite() && t.abs() <= 1.0));
            let bad_weight = block.weight.iter().any(|w| !(w.is_finite() && *w >= 0.0));
            if bad_tsdf || bad_weight {
                return Err(MapFormatError::Content {
                    reason: format!("block {b} holds a TSDF outside [-1, 1] or a bad weight"),
                }
                .into());
            }
            block.recompute_sign_bits();
            blocks.push(Arc::new(block));
        }
        debug_assert_eq!(r.at, body.len());
        let _ = BLOCK_SIDE;
        TsdfVolume::from_parts(config, generation, blocks)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::test_scene::{plane_depth, test_camera};
    use crate::geometry::Pose;

    fn small_volume() -> TsdfVolume {
        let camera = test_camera();
        let mut volume = TsdfVolume::new(TsdfConfig {
            voxel_size_m: 0.002,
            truncation_m: 0.006,
            parallel: false,
            ..TsdfConfig::default()
        })
        .expect("valid");
        volume
            .integrate(
                &camera,
                &Pose::identity(),
                &plane_depth(&camera, 0.05),
                None,
            )
            .expect("ok");
        volume
    }

    #[test]
    fn round_trip_is_exact() {
        let volume = small_volume();
        let bytes = volume.to_bytes();
        assert_eq!(
            bytes.len(),
            HEADER_BYTES + volume.block_count() * BLOCK_BYTES + 8
        );
        let loaded = TsdfVolume::from_bytes(&bytes, false).expect("loads");
        assert_eq!(loaded.to_bytes(), bytes);
        assert_eq!(loaded.generation(), volume.generation());
        assert_eq!(loaded.extract_mesh(), volume.extract_mesh());
    }

    /// The layout of the module docs written value by value, the plainest possible writer.
    fn reference_bytes(volume: &TsdfVolume) -> Vec<u8> {
        let c = volume.config();
        let mut out = Vec::new();
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        for v in [c.voxel_size_m, c.truncation_m, c.min_depth_m, c.max_depth_m] {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(&c.max_weight.to_le_bytes());
        out.push(c.sdf_mode as u8);
        out.extend_from_slice(&c.behind_band_voxels.to_le_bytes());
        out.extend_from_slice(&c.depth_noise_rel.to_le_bytes());
        out.extend_from_slice(&volume.generation().to_le_bytes());
        out.extend_from_slice(&(volume.block_count() as u64).to_le_bytes());
        for b in volume.blocks() {
            for v in [b.coord.x, b.coord.y, b.coord.z] {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(&b.modified_generation.to_le_bytes());
            b.tsdf
                .iter()
                .for_each(|t| out.extend_from_slice(&t.to_le_bytes()));
            b.weight
                .iter()
                .for_each(|w| out.extend_from_slice(&w.to_le_bytes()));
            b.color.iter().for_each(|rgb| out.extend_from_slice(rgb));
        }
        let checksum = fnv1a64(&out);
        out.extend_from_slice(&checksum.to_le_bytes());
        out
    }

    #[test]
    fn parallel_sequential_and_prefixed_writers_give_the_documented_bytes() {
        let serial = small_volume();
        let want = reference_bytes(&serial);
        assert_eq!(serial.to_bytes(), want);
        let parallel = TsdfVolume::from_bytes(&want, true).expect("loads");
        assert!(parallel.config().parallel && parallel.block_count() > 10);
        assert_eq!(parallel.to_bytes(), want);
        // A prefix is kept as is and left out of the checksum.
        let unsealed = parallel.to_unsealed_bytes(b"HEADER".to_vec());
        assert_eq!(unsealed.len(), 6 + want.len() - CHECKSUM_BYTES);
        let sealed = unsealed.seal();
        assert_eq!(&sealed[..6], b"HEADER");
        assert_eq!(&sealed[6..], &want[..]);
    }

    #[test]
    fn the_piecewise_writer_gives_the_sealed_bytes() {
        let volume = small_volume();
        let frozen = volume.freeze();
        let want = frozen.to_unsealed_bytes(b"HEADER".to_vec()).seal();
        // Pieces of 3 (the last one short), and the default (one piece here).
        assert!(volume.block_count() > 7 && !volume.block_count().is_multiple_of(3));
        let mut streamed = Vec::new();
        frozen
            .write_sealed_in_pieces(b"HEADER", &mut streamed, 3)
            .expect("writes into memory");
        assert_eq!(streamed, want);
        let mut streamed = Vec::new();
        frozen
            .write_sealed(b"HEADER", &mut streamed)
            .expect("writes into memory");
        assert_eq!(streamed, want);
        // An empty map too.
        let empty = TsdfVolume::new(*volume.config()).expect("valid").freeze();
        let mut streamed = Vec::new();
        empty.write_sealed(b"", &mut streamed).expect("writes");
        assert_eq!(streamed, empty.to_unsealed_bytes(Vec::new()).seal());
    }

    #[test]
    fn refuses_truncated_foreign_and_corrupt_bytes() {
        let bytes = small_volume().to_bytes();
        let err = TsdfVolume::from_bytes(&bytes[..bytes.len() - 100], false).unwrap_err();
        assert!(
            matches!(err, FusionError::Map(MapFormatError::Length { .. })),
            "{err}"
        );
        assert!(err.to_string().contains("truncated"), "{err}");
        assert!(matches!(
            TsdfVolume::from_bytes(&bytes[..20], false),
            Err(FusionError::Map(MapFormatError::Length { .. }))
        ));
        assert!(matches!(
            TsdfVolume::from_bytes(b"PLY\nformat", false),
            Err(FusionError::Map(MapFormatError::BadMagic))
        ));
        // Version 1 (before the point-to-plane mode and the behind-surface band) is refused.
        let mut other_version = bytes.clone();
        other_version[8..12].copy_from_slice(&1u32.to_le_bytes());
        let err = TsdfVolume::from_bytes(&other_version, false).unwrap_err();
        assert_eq!(
            err,
            FusionError::Map(MapFormatError::UnsupportedVersion {
                found: 1,
                supported: 2
            })
        );
        let mut flipped = bytes.clone();
        let mid = bytes.len() / 2;
        flipped[mid] ^= 0x40;
        assert!(matches!(
            TsdfVolume::from_bytes(&flipped, false),
            Err(FusionError::Map(MapFormatError::Checksum { .. }))
        ));
    }
}
