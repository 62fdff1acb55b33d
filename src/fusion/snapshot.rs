//! The fusion node's snapshot container: the map state a restarted node resumes from. A small
//! header (magic, version, map epoch, keyframes fused, the last keyframe id) followed by the
//! volume's own format ([`TsdfVolume::to_unsealed_bytes`], with its own magic, version and
//! checksum). Bytes only: writing the file is `io`'s ([`crate::io::write_atomic`]).

use super::{FusionError, TsdfVolume};

/// First bytes of a snapshot.
pub const SNAPSHOT_MAGIC: &[u8; 8] = b"EDAMSNAP";
/// The container version this build writes and reads.
pub const SNAPSHOT_VERSION: u32 = 1;
/// Bytes of the header before the volume.
const HEAD: usize = 8 + 4 + 1 + 4 + 8 + 1 + 4;

/// Errors of the snapshot container (the volume's own are [`FusionError::Map`]).
#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    /// Not a snapshot, or shorter than its header.
    #[error(
        "not an edam map snapshot (expected the magic bytes \"EDAMSNAP\" and a {HEAD}-byte header)"
    )]
    NotSnapshot,
    /// Another container version.
    #[error("snapshot format version {found}, this build reads version {SNAPSHOT_VERSION}")]
    Version {
        /// Version in the bytes.
        found: u32,
    },
    /// The volume after the header.
    #[error(transparent)]
    Volume(#[from] FusionError),
}

/// The map state a snapshot restores.
#[derive(Debug)]
pub struct Snapshot {
    /// The tracker's map epoch the volume belongs to.
    pub map_epoch: Option<u32>,
    /// Keyframes fused into it.
    pub keyframes: u64,
    /// The last keyframe id fused.
    pub last_keyframe_id: Option<u32>,
    /// The volume.
    pub volume: TsdfVolume,
}

/// The header that precedes the volume's bytes.
pub fn snapshot_header(
    map_epoch: Option<u32>,
    keyframes: u64,
    last_keyframe_id: Option<u32>,
) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEAD);
    out.extend_from_slice(SNAPSHOT_MAGIC);
    out.extend_from_slice(&SNAPSHOT_VERSION.to_le_bytes());
    out.push(u8::from(map_epoch.is_some()));
    out.extend_from_slice(&map_epoch.unwrap_or(0).to_le_bytes());
    out.extend_from_slice(&keyframes.to_le_bytes());
    out.push(u8::from(last_keyframe_id.is_some()));
    out.extend_from_slice(&last_keyframe_id.unwrap_or(0).to_le_bytes());
    out
}

/// Parses a snapshot, refused whole when anything is wrong (header, volume, checksum).
pub fn parse_snapshot(bytes: &[u8], parallel: bool) -> Result<Snapshot, SnapshotError> {
    if bytes.len() < HEAD || &bytes[..8] != SNAPSHOT_MAGIC {
        return Err(SnapshotError::NotSnapshot);
    }
    let u32_at =
        |i: usize| u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
    let found = u32_at(8);
    if found != SNAPSHOT_VERSION {
        return Err(SnapshotError::Version { found });
    }
    let map_epoch = (bytes[12] == 1).then(|| u32_at(13));
    let mut k = [0u8; 8];
    k.copy_from_slice(&bytes[17..25]);
    let keyframes = u64::from_le_bytes(k);
    let last_keyframe_id = (bytes[25] == 1).then(|| u32_at(26));
    let volume = TsdfVolume::from_bytes(&bytes[HEAD..], parallel)?;
    Ok(Snapshot {
        map_epoch,
        keyframes,
        last_keyframe_id,
        volume,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_header_is_checked_before_the_volume() {
        let head = snapshot_header(Some(7), 42, None);
        assert_eq!(head.len(), HEAD);
        // A header alone: the volume after it is refused, not the header.
        assert!(matches!(
            parse_snapshot(&head, false),
            Err(SnapshotError::Volume(_))
        ));
        let mut newer = head.clone();
        newer[8..12].copy_from_slice(&2u32.to_le_bytes());
        let e = parse_snapshot(&newer, false).unwrap_err();
        assert!(matches!(e, SnapshotError::Version { found: 2 }), "{e}");
        assert!(matches!(
            parse_snapshot(&head[..HEAD - 1], false),
            Err(SnapshotError::NotSnapshot)
        ));
        assert!(matches!(
            parse_snapshot(b"EDAMTSDF and more bytes than a header", false),
            Err(SnapshotError::NotSnapshot)
        ));
    }
}
