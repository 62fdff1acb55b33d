//! File formats: datasets (TUM RGB-D, Hamlyn rectified, the original EDaM test layout),
//! 8- and 16-bit PNG / JPEG images, trajectories (TUM, KITTI), PLY meshes and rosbag2
//! recordings (MCAP and sqlite3).
//!
//! This is the layer that touches files; everything it returns is a core type (`Image`,
//! `Pose`, `TriangleMesh`, `PinholeCamera`). Every error names the file (and the line, for
//! text formats) and what was expected.

pub mod bag;
pub mod dataset;
pub mod npy;
pub mod ply;
pub mod png;
pub mod trajectory;

use std::path::{Path, PathBuf};
use thiserror::Error;

use crate::geometry::CameraError;

/// Creates the folder `path` is in (and its parents) if it does not exist.
pub fn create_parent_folder(path: &Path) -> Result<(), IoError> {
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(|e| IoError::Os {
            path: parent.to_path_buf(),
            action: "cannot create folder",
            source: e,
        })?;
    }
    Ok(())
}

/// Writes `bytes` to `path` through a temporary file beside it and a rename, so that a
/// process killed mid-write leaves the previous file intact; creates the folder.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    write_atomic_with(path, |out| out.write_all(bytes))
}

/// Like [`write_atomic`], with the bytes written by `write` into the temporary file as they
/// come (buffered), so that they need not be in memory all at once (the map snapshot).
pub fn write_atomic_with(
    path: &Path,
    write: impl FnOnce(&mut dyn std::io::Write) -> std::io::Result<()>,
) -> Result<(), IoError> {
    let os = |action: &'static str, e: std::io::Error| IoError::Os {
        path: path.to_path_buf(),
        action,
        source: e,
    };
    create_parent_folder(path)?;
    let tmp = path.with_extension("tmp");
    let file = std::fs::File::create(&tmp).map_err(|e| os("cannot write", e))?;
    // Pieces as large as the buffer or larger (the snapshot's) go to the file directly.
    let mut out = std::io::BufWriter::with_capacity(1 << 16, file);
    write(&mut out)
        .and_then(|()| std::io::Write::flush(&mut out))
        .map_err(|e| os("cannot write", e))?;
    drop(out);
    std::fs::rename(&tmp, path).map_err(|e| os("cannot rename into place", e))
}

/// Errors from reading or writing files.
#[derive(Debug, Error)]
pub enum IoError {
    /// The operating system refused a read or write.
    #[error("{path}: {action}: {source}")]
    Os {
        /// The file or folder.
        path: PathBuf,
        /// What was being done ("cannot read", "cannot create folder", ...).
        action: &'static str,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A file that must exist does not.
    #[error("{path}: missing; expected {expected}")]
    Missing {
        /// The missing path.
        path: PathBuf,
        /// What it should have held.
        expected: String,
    },
    /// An image could not be decoded or encoded.
    #[error("{path}: cannot decode or encode the image: {source}")]
    Image {
        /// The image file.
        path: PathBuf,
        /// The codec's error.
        source: image::ImageError,
    },
    /// An image has the wrong pixel type.
    #[error("{path}: expected {expected}, got {got}")]
    PixelFormat {
        /// The image file.
        path: PathBuf,
        /// What was expected.
        expected: &'static str,
        /// What the file holds.
        got: String,
    },
    /// An image or depth map has the wrong size.
    #[error(
        "{path}: expected {expected_width}x{expected_height} pixels ({reason}), got {got_width}x{got_height}"
    )]
    Size {
        /// The image file.
        path: PathBuf,
        /// Expected width.
        expected_width: u32,
        /// Expected height.
        expected_height: u32,
        /// Actual width.
        got_width: u32,
        /// Actual height.
        got_height: u32,
        /// Where the expectation comes from.
        reason: &'static str,
    },
    /// A line of a text file is malformed.
    #[error("{path}:{line}: {message}")]
    Parse {
        /// The text file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What was expected.
        message: String,
    },
    /// A binary file's structure is wrong.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// The camera intrinsics are invalid.
    #[error("{path}: {source}")]
    Camera {
        /// The intrinsics file.
        path: PathBuf,
        /// Why the camera is invalid.
        source: CameraError,
    },
    /// A folder does not look like any known dataset layout.
    #[error("{path}: not a known dataset layout ({message})")]
    UnknownLayout {
        /// The folder.
        path: PathBuf,
        /// What was looked for and what was found.
        message: String,
    },
    /// A file or folder is not a rosbag2 recording edam can read.
    #[error("{path}: not a rosbag2 bag: {message}")]
    NotABag {
        /// The file or folder.
        path: PathBuf,
        /// What was expected and what was found.
        message: String,
    },
    /// A bag uses a storage, compression or encoding edam does not read.
    #[error("{path}: {what} '{got}' is not supported; expected {expected}")]
    BagUnsupported {
        /// The bag file or metadata.yaml.
        path: PathBuf,
        /// Which property ("storage_identifier", "message encoding", ...).
        what: &'static str,
        /// The value found.
        got: String,
        /// What edam reads.
        expected: &'static str,
    },
    /// A bag file ends before its end: an interrupted recording or a partial copy.
    #[error("{path}: truncated: {message}")]
    BagTruncated {
        /// The bag file.
        path: PathBuf,
        /// What is missing, and how to repair it.
        message: String,
    },
    /// A field of a rosbag2 metadata.yaml is missing or has the wrong type.
    #[error("{path}: field '{field}': {message}")]
    BagMetadata {
        /// The metadata.yaml.
        path: PathBuf,
        /// The field, as a path (`rosbag2_bagfile_information.files[0].path`).
        field: String,
        /// What was expected.
        message: String,
    },
    /// A topic asked for or written is not declared in the bag, or is declared twice.
    #[error("{path}: topic '{topic}': {message}")]
    BagTopic {
        /// The bag.
        path: PathBuf,
        /// The topic name.
        topic: String,
        /// What is wrong.
        message: String,
    },
    /// An output folder already holds files, which edam will not overwrite.
    #[error("{path}: {message}")]
    OutputExists {
        /// The folder.
        path: PathBuf,
        /// What was to be written there.
        message: String,
    },
    /// A frame index is past the end of the sequence.
    #[error("frame {index} requested, but the sequence at {path} has {len} frames")]
    FrameIndex {
        /// The dataset root.
        path: PathBuf,
        /// Requested index.
        index: usize,
        /// Number of frames.
        len: usize,
    },
}

/// Reads a whole text file.
pub(crate) fn read_text(path: &Path) -> Result<String, IoError> {
    std::fs::read_to_string(path).map_err(|source| os_error(path, "cannot read", source))
}

/// Writes a whole file, creating or replacing it.
pub(crate) fn write_file(path: &Path, bytes: &[u8]) -> Result<(), IoError> {
    std::fs::write(path, bytes).map_err(|source| os_error(path, "cannot write", source))
}

/// Creates a folder and its parents.
pub(crate) fn create_dir(path: &Path) -> Result<(), IoError> {
    std::fs::create_dir_all(path).map_err(|source| os_error(path, "cannot create folder", source))
}

/// An [`IoError::Os`], or [`IoError::Missing`] when the file is not there.
pub(crate) fn os_error(path: &Path, action: &'static str, source: std::io::Error) -> IoError {
    if source.kind() == std::io::ErrorKind::NotFound {
        IoError::Missing {
            path: path.to_path_buf(),
            expected: "an existing file".into(),
        }
    } else {
        IoError::Os {
            path: path.to_path_buf(),
            action,
            source,
        }
    }
}
