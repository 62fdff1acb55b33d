//! ROS 2 serialisation: the CDR bytes rosbag2 stores and DDS carries, and the message
//! definition texts MCAP files carry as schemas.
//!
//! A serialized ROS 2 message is a 4-byte encapsulation header (`00 01` = plain CDR little
//! endian, `00 00` = big endian, then two option bytes that may hold a padding count) followed
//! by the XCDR1 body, whose alignment counts from the first byte after the header. The codec is
//! `cdr-encoding`, the one RustDDS uses, so what we record is byte for byte what we publish;
//! golden files written by the independent `rosbags` implementation check it
//! (`tests/data/cdr/`).

use byteorder::{BigEndian, LittleEndian};
use serde::Serialize;
use serde::de::DeserializeOwned;

use super::convert::MsgError;

/// Encapsulation header of plain CDR, little endian, no options: what ROS 2 writes.
pub const CDR_LE_HEADER: [u8; 4] = [0x00, 0x01, 0x00, 0x00];

/// Bytes of the encapsulation header.
pub const HEADER_LEN: usize = 4;

/// Serializes a message as ROS 2 stores it: [`CDR_LE_HEADER`] and the little-endian XCDR1 body,
/// without trailing padding (as `rosbags` and rmw_cyclonedds write it).
pub fn encode<T: Serialize>(msg: &T) -> Result<Vec<u8>, MsgError> {
    let mut out = Vec::with_capacity(64);
    out.extend_from_slice(&CDR_LE_HEADER);
    // The serializer aligns relative to the bytes it has written itself, which is exactly
    // XCDR1's rule of counting from the byte after the header.
    cdr_encoding::to_writer::<T, LittleEndian, _>(&mut out, msg).map_err(|e| MsgError::Cdr {
        what: short_type_name::<T>().to_string(),
        message: format!("cannot encode: {e}"),
    })?;
    Ok(out)
}

/// Deserializes a message from ROS 2 serialized bytes (header included). `what` names the
/// source (a topic, a bag) for the error message.
///
/// Accepts plain CDR in either byte order, ignores the option bytes (padding count) and up to
/// three bytes of trailing alignment padding; more unread bytes mean the bytes hold another
/// type, which is an error rather than a silently wrong message.
pub fn decode<T: DeserializeOwned>(bytes: &[u8], what: &str) -> Result<T, MsgError> {
    let type_name = short_type_name::<T>();
    let err = |message: String| MsgError::Cdr {
        what: what.to_string(),
        message,
    };
    let Some((header, body)) = bytes.split_first_chunk::<HEADER_LEN>() else {
        return Err(err(format!(
            "{} bytes cannot be a serialized {type_name}: a CDR message starts with a 4-byte \
             encapsulation header",
            bytes.len()
        )));
    };
    let decoded = match [header[0], header[1]] {
        [0x00, 0x01] => cdr_encoding::from_bytes::<T, LittleEndian>(body),
        [0x00, 0x00] => cdr_encoding::from_bytes::<T, BigEndian>(body),
        [a, b] => {
            return Err(err(format!(
                "encapsulation {a:02x} {b:02x} is not plain CDR (expected 00 01 little endian \
                 or 00 00 big endian; XCDR2 / parameter lists are not supported)"
            )));
        }
    };
    let (value, consumed) = decoded.map_err(|e| {
        err(format!(
            "not a valid {type_name} ({} body bytes): {e}",
            body.len()
        ))
    })?;
    let left = body.len().saturating_sub(consumed);
    if left > 3 {
        return Err(err(format!(
            "{left} bytes left after a {type_name} of {consumed} bytes: the data holds another \
             message type"
        )));
    }
    Ok(value)
}

/// The last path segment of a Rust type name, for error messages.
fn short_type_name<T>() -> &'static str {
    let full = std::any::type_name::<T>();
    let base = full.split('<').next().unwrap_or(full);
    base.rsplit("::").next().unwrap_or(base)
}

/// The `.msg` texts of every type edam uses (standard definitions without their comments, and
/// edam_msgs as written), keyed by full name.
const DEFINITIONS: &[(&str, &str)] = &[
    (
        "builtin_interfaces/msg/Time",
        include_str!("definitions/builtin_interfaces/Time.msg"),
    ),
    (
        "builtin_interfaces/msg/Duration",
        include_str!("definitions/builtin_interfaces/Duration.msg"),
    ),
    (
        "std_msgs/msg/Header",
        include_str!("definitions/std_msgs/Header.msg"),
    ),
    (
        "std_msgs/msg/ColorRGBA",
        include_str!("definitions/std_msgs/ColorRGBA.msg"),
    ),
    (
        "sensor_msgs/msg/Image",
        include_str!("definitions/sensor_msgs/Image.msg"),
    ),
    (
        "sensor_msgs/msg/CompressedImage",
        include_str!("definitions/sensor_msgs/CompressedImage.msg"),
    ),
    (
        "sensor_msgs/msg/CameraInfo",
        include_str!("definitions/sensor_msgs/CameraInfo.msg"),
    ),
    (
        "sensor_msgs/msg/RegionOfInterest",
        include_str!("definitions/sensor_msgs/RegionOfInterest.msg"),
    ),
    (
        "geometry_msgs/msg/Point",
        include_str!("definitions/geometry_msgs/Point.msg"),
    ),
    (
        "geometry_msgs/msg/Vector3",
        include_str!("definitions/geometry_msgs/Vector3.msg"),
    ),
    (
        "geometry_msgs/msg/Quaternion",
        include_str!("definitions/geometry_msgs/Quaternion.msg"),
    ),
    (
        "geometry_msgs/msg/Pose",
        include_str!("definitions/geometry_msgs/Pose.msg"),
    ),
    (
        "geometry_msgs/msg/PoseStamped",
        include_str!("definitions/geometry_msgs/PoseStamped.msg"),
    ),
    (
        "geometry_msgs/msg/Transform",
        include_str!("definitions/geometry_msgs/Transform.msg"),
    ),
    (
        "geometry_msgs/msg/TransformStamped",
        include_str!("definitions/geometry_msgs/TransformStamped.msg"),
    ),
    (
        "nav_msgs/msg/Path",
        include_str!("definitions/nav_msgs/Path.msg"),
    ),
    (
        "tf2_msgs/msg/TFMessage",
        include_str!("definitions/tf2_msgs/TFMessage.msg"),
    ),
    (
        "visualization_msgs/msg/Marker",
        include_str!("definitions/visualization_msgs/Marker.msg"),
    ),
    (
        "visualization_msgs/msg/UVCoordinate",
        include_str!("definitions/visualization_msgs/UVCoordinate.msg"),
    ),
    (
        "visualization_msgs/msg/MeshFile",
        include_str!("definitions/visualization_msgs/MeshFile.msg"),
    ),
    (
        "diagnostic_msgs/msg/DiagnosticArray",
        include_str!("definitions/diagnostic_msgs/DiagnosticArray.msg"),
    ),
    (
        "diagnostic_msgs/msg/DiagnosticStatus",
        include_str!("definitions/diagnostic_msgs/DiagnosticStatus.msg"),
    ),
    (
        "diagnostic_msgs/msg/KeyValue",
        include_str!("definitions/diagnostic_msgs/KeyValue.msg"),
    ),
    (
        "rosgraph_msgs/msg/Clock",
        include_str!("definitions/rosgraph_msgs/Clock.msg"),
    ),
    (
        "edam_msgs/msg/PseudoRgbd",
        include_str!("../../msgs/msg/PseudoRgbd.msg"),
    ),
    (
        "edam_msgs/msg/Keyframe",
        include_str!("../../msgs/msg/Keyframe.msg"),
    ),
    (
        "edam_msgs/msg/MeshChunk",
        include_str!("../../msgs/msg/MeshChunk.msg"),
    ),
    (
        "edam_msgs/msg/KeyframePose",
        include_str!("../../msgs/msg/KeyframePose.msg"),
    ),
    (
        "edam_msgs/msg/KeyframePoses",
        include_str!("../../msgs/msg/KeyframePoses.msg"),
    ),
];

const PRIMITIVES: &[&str] = &[
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16", "int32",
    "uint32", "int64", "uint64", "string", "wstring",
];

/// The type names edam has definitions for (`pkg/msg/Type`).
pub fn known_types() -> impl Iterator<Item = &'static str> {
    DEFINITIONS.iter().map(|(name, _)| *name)
}

/// `pkg/Type` or `pkg/msg/Type` as `pkg/msg/Type`.
fn full_name(name: &str) -> String {
    match name.split('/').collect::<Vec<_>>().as_slice() {
        [pkg, ty] => format!("{pkg}/msg/{ty}"),
        _ => name.to_string(),
    }
}

fn own_text(full: &str) -> Option<&'static str> {
    DEFINITIONS
        .iter()
        .find(|(name, _)| *name == full)
        .map(|(_, text)| *text)
}

/// The non-primitive field types of a `.msg` text, as full names, in order of appearance.
fn dependencies(full: &str, text: &str) -> Vec<String> {
    let pkg = full.split('/').next().unwrap_or("");
    let mut out = Vec::new();
    for line in text.lines() {
        let line = line.split('#').next().unwrap_or("").trim();
        let Some(ty) = line.split_whitespace().next() else {
            continue;
        };
        // `float64[9]`, `string<=8`, `Point[<=4]`: the element type without bounds.
        let base = ty.split(['[', '<']).next().unwrap_or(ty);
        if base.is_empty() || PRIMITIVES.contains(&base) {
            continue;
        }
        let dep = if base.contains('/') {
            full_name(base)
        } else {
            format!("{pkg}/msg/{base}")
        };
        if !out.contains(&dep) {
            out.push(dep);
        }
    }
    out
}

/// The complete `ros2msg` definition of a type as rosbag2_storage_mcap writes it into an MCAP
/// schema: the type's `.msg` text, then every type it depends on (recursively, each once) after
/// a line of 80 `=` and a line `MSG: pkg/msg/Type`. `None` for a type edam does not know
/// (`type_name` is `pkg/msg/Type` or `pkg/Type`).
pub fn message_definition(type_name: &str) -> Option<String> {
    let top = full_name(type_name);
    let mut out = with_newline(own_text(&top)?);
    let mut done = vec![top.clone()];
    let mut todo = dependencies(&top, own_text(&top)?);
    todo.reverse();
    while let Some(dep) = todo.pop() {
        if done.contains(&dep) {
            continue;
        }
        let text = own_text(&dep)?;
        out.push_str(&"=".repeat(80));
        out.push_str("\nMSG: ");
        out.push_str(&dep);
        out.push('\n');
        out.push_str(&with_newline(text));
        // Depth first, in field order, as rosbags and rosbag2 list them.
        let mut nested = dependencies(&dep, text);
        nested.reverse();
        todo.extend(nested);
        done.push(dep);
    }
    Some(out)
}

fn with_newline(text: &str) -> String {
    let mut s = text.to_string();
    if !s.ends_with('\n') {
        s.push('\n');
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{Header, Image, PoseStamped, Time};

    fn header() -> Header {
        Header {
            stamp: Time {
                sec: 7,
                nanosec: 500,
            },
            frame_id: "cam".into(),
        }
    }

    #[test]
    fn header_bytes_by_hand() {
        // sec, nanosec, then the string length with its NUL, "cam\0".
        let bytes = encode(&header()).unwrap();
        let want: Vec<u8> = [
            &CDR_LE_HEADER[..],
            &7i32.to_le_bytes(),
            &500u32.to_le_bytes(),
            &4u32.to_le_bytes(),
            b"cam\0",
        ]
        .concat();
        assert_eq!(bytes, want);
        assert_eq!(decode::<Header>(&bytes, "t").unwrap(), header());
    }

    #[test]
    fn alignment_counts_from_after_the_header() {
        // Header is 16 bytes, so the f64 position starts 8-aligned after the body start only
        // if the four header bytes are not counted.
        let msg = PoseStamped {
            header: Header {
                stamp: Time::default(),
                frame_id: "abcde".into(),
            },
            ..Default::default()
        };
        let bytes = encode(&msg).unwrap();
        // body: 8 (stamp) + 4 (len) + 6 ("abcde\0") = 18, pad to 24, 7 f64.
        assert_eq!(bytes.len(), 4 + 24 + 7 * 8);
        assert_eq!(&bytes[4 + 18..4 + 24], &[0; 6]);
        assert_eq!(decode::<PoseStamped>(&bytes, "t").unwrap(), msg);
    }

    #[test]
    fn big_endian_decodes() {
        let mut bytes = vec![0x00, 0x00, 0x00, 0x00];
        bytes.extend_from_slice(&7i32.to_be_bytes());
        bytes.extend_from_slice(&500u32.to_be_bytes());
        bytes.extend_from_slice(&4u32.to_be_bytes());
        bytes.extend_from_slice(b"cam\0");
        assert_eq!(decode::<Header>(&bytes, "t").unwrap(), header());
    }

    #[test]
    fn padding_is_ignored_and_excess_is_an_error() {
        let mut bytes = encode(&header()).unwrap();
        bytes[3] = 1; // padding count in the options
        bytes.push(0);
        assert_eq!(decode::<Header>(&bytes, "t").unwrap(), header());
        bytes.extend_from_slice(&[0; 4]);
        let e = decode::<Header>(&bytes, "/topic").unwrap_err().to_string();
        assert!(
            e.contains("/topic") && e.contains("another message type"),
            "{e}"
        );
    }

    #[test]
    fn bad_input_names_the_source() {
        let e = decode::<Header>(&[0, 1], "/a").unwrap_err().to_string();
        assert!(e.starts_with("/a:") && e.contains("4-byte"), "{e}");
        let e = decode::<Header>(&[0, 7, 0, 0, 1, 2, 3, 4], "/b")
            .unwrap_err()
            .to_string();
        assert!(e.contains("00 07") && e.contains("XCDR2"), "{e}");
        let mut bytes = encode(&Image::default()).unwrap();
        bytes.truncate(bytes.len() - 3);
        let e = decode::<Image>(&bytes, "/c").unwrap_err().to_string();
        assert!(e.starts_with("/c:") && e.contains("Image"), "{e}");
    }

    #[test]
    fn absurd_lengths_are_errors_not_allocations() {
        // A CameraInfo whose distortion list claims 2^32 - 1 doubles.
        let mut bytes = encode(&crate::msgs::CameraInfo::default()).unwrap();
        // header (8 + 4 + 1, pad to 16), height, width, distortion_model "" (4 + 1, pad): d's
        // length sits at body offset 32.
        assert_eq!(&bytes[4 + 32..4 + 36], &0u32.to_le_bytes());
        bytes[4 + 32..4 + 36].copy_from_slice(&u32::MAX.to_le_bytes());
        let e = decode::<crate::msgs::CameraInfo>(&bytes, "/info")
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("/info:"), "{e}");
        let mut bytes = encode(&Image::default()).unwrap();
        let n = bytes.len();
        bytes[n - 4..].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(decode::<Image>(&bytes, "/img").is_err());
    }

    #[test]
    fn definitions_resolve_every_dependency() {
        for name in known_types() {
            let def = message_definition(name)
                .unwrap_or_else(|| panic!("{name}: a dependency has no definition"));
            assert!(def.ends_with('\n'));
        }
        assert_eq!(
            message_definition("std_msgs/Header"),
            message_definition("std_msgs/msg/Header")
        );
        assert!(message_definition("std_msgs/msg/String").is_none());
    }

    #[test]
    fn definition_layout_is_rosbag2s() {
        let def = message_definition("geometry_msgs/msg/PoseStamped").unwrap();
        let sep = format!("{}\n", "=".repeat(80));
        let parts: Vec<&str> = def.split(&sep).collect();
        let names: Vec<&str> = parts[1..]
            .iter()
            .map(|p| p.lines().next().unwrap())
            .collect();
        assert_eq!(
            names,
            [
                "MSG: std_msgs/msg/Header",
                "MSG: builtin_interfaces/msg/Time",
                "MSG: geometry_msgs/msg/Pose",
                "MSG: geometry_msgs/msg/Point",
                "MSG: geometry_msgs/msg/Quaternion",
            ]
        );
        assert!(parts[0].starts_with("std_msgs/Header header\n"));
    }
}
