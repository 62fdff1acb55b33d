//! ROS 2 wire types: hand-written serde structs in the exact field order of their `.msg`
//! definitions (the standard messages edam uses and `msgs/` = `edam_msgs`), so CDR
//! serialisation matches every other ROS 2 implementation. They are not domain types: the
//! validating conversions into core types live in [`convert`].
//!
//! Field order is checked against the `.msg` files by `tests/integration/msgs.rs`.

pub mod cdr;
pub mod compressed;
pub mod convert;

use serde::{Deserialize, Serialize};

/// `builtin_interfaces/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds, `[0, 1e9)`.
    pub nanosec: u32,
}

/// `builtin_interfaces/Duration`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Duration {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds, `[0, 1e9)`.
    pub nanosec: u32,
}

/// `std_msgs/Header`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Header {
    /// Acquisition time.
    pub stamp: Time,
    /// Coordinate frame.
    pub frame_id: String,
}

/// `std_msgs/ColorRGBA`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct ColorRgba {
    /// Red, 0-1.
    pub r: f32,
    /// Green, 0-1.
    pub g: f32,
    /// Blue, 0-1.
    pub b: f32,
    /// Alpha, 0-1.
    pub a: f32,
}

/// `sensor_msgs/Image`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Image {
    /// Stamp and camera frame.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel encoding (`rgb8`, `bgr8`, `mono8`, `32FC1`, `16UC1`, ...).
    pub encoding: String,
    /// 1 if multi-byte values are big endian.
    pub is_bigendian: u8,
    /// Row length in bytes.
    pub step: u32,
    /// Pixels, `step * height` bytes.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/CompressedImage`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct CompressedImage {
    /// Stamp and camera frame.
    pub header: Header,
    /// `jpeg` or `png`.
    pub format: String,
    /// Compressed bytes.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `sensor_msgs/RegionOfInterest`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RegionOfInterest {
    /// Left column.
    pub x_offset: u32,
    /// Top row.
    pub y_offset: u32,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Whether the region must be rectified.
    pub do_rectify: bool,
}

/// `sensor_msgs/CameraInfo`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct CameraInfo {
    /// Stamp and camera frame.
    pub header: Header,
    /// Image rows.
    pub height: u32,
    /// Image columns.
    pub width: u32,
    /// `plumb_bob`, `rational_polynomial`, ... (edam needs rectified images: zero distortion).
    pub distortion_model: String,
    /// Distortion coefficients.
    pub d: Vec<f64>,
    /// Row-major 3x3 intrinsics of the raw images.
    pub k: [f64; 9],
    /// Rectification rotation.
    pub r: [f64; 9],
    /// Row-major 3x4 projection of the rectified images.
    pub p: [f64; 12],
    /// Horizontal binning.
    pub binning_x: u32,
    /// Vertical binning.
    pub binning_y: u32,
    /// Region of interest.
    pub roi: RegionOfInterest,
}

/// `geometry_msgs/Point`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Point {
    /// x, metres.
    pub x: f64,
    /// y, metres.
    pub y: f64,
    /// z, metres.
    pub z: f64,
}

/// `geometry_msgs/Vector3`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Vector3 {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
}

/// `geometry_msgs/Quaternion`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quaternion {
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
    /// z.
    pub z: f64,
    /// w.
    pub w: f64,
}

impl Default for Quaternion {
    /// The identity, as the ROS 2 message default is.
    fn default() -> Self {
        Self {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }
    }
}

/// `geometry_msgs/Pose`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseMsg {
    /// Position, metres.
    pub position: Point,
    /// Orientation.
    pub orientation: Quaternion,
}

/// `geometry_msgs/PoseStamped`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PoseStamped {
    /// Stamp and parent frame.
    pub header: Header,
    /// The pose.
    pub pose: PoseMsg,
}

/// `geometry_msgs/Transform`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Transform {
    /// Translation, metres.
    pub translation: Vector3,
    /// Rotation.
    pub rotation: Quaternion,
}

/// `geometry_msgs/TransformStamped`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TransformStamped {
    /// Stamp and parent frame.
    pub header: Header,
    /// Child frame.
    pub child_frame_id: String,
    /// `parent_from_child`.
    pub transform: Transform,
}

/// `nav_msgs/Path`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Path {
    /// Stamp and frame.
    pub header: Header,
    /// Poses in order.
    pub poses: Vec<PoseStamped>,
}

/// `tf2_msgs/TFMessage`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct TfMessage {
    /// Transforms.
    pub transforms: Vec<TransformStamped>,
}

/// `visualization_msgs/UVCoordinate`.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct UvCoordinate {
    /// u.
    pub u: f32,
    /// v.
    pub v: f32,
}

/// `visualization_msgs/MeshFile`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct MeshFile {
    /// File name (for its extension).
    pub filename: String,
    /// File contents.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
}

/// `visualization_msgs/Marker` (Humble / Jazzy layout).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Marker {
    /// Stamp and frame.
    pub header: Header,
    /// Namespace.
    pub ns: String,
    /// Id within the namespace.
    pub id: i32,
    /// Shape (`TRIANGLE_LIST` = 11).
    #[serde(rename = "type")]
    pub kind: i32,
    /// `ADD` = 0, `DELETE` = 2, `DELETEALL` = 3.
    pub action: i32,
    /// Pose of the marker frame.
    pub pose: PoseMsg,
    /// Scale.
    pub scale: Vector3,
    /// Colour when `colors` is empty.
    pub color: ColorRgba,
    /// How long to keep it (0 = forever).
    pub lifetime: Duration,
    /// Whether to re-transform with the frame.
    pub frame_locked: bool,
    /// Points (vertices of the triangles for `TRIANGLE_LIST`).
    pub points: Vec<Point>,
    /// Per-point colours.
    pub colors: Vec<ColorRgba>,
    /// Texture resource.
    pub texture_resource: String,
    /// Texture.
    pub texture: CompressedImage,
    /// Texture coordinates.
    pub uv_coordinates: Vec<UvCoordinate>,
    /// Text.
    pub text: String,
    /// Mesh resource.
    pub mesh_resource: String,
    /// Embedded mesh file.
    pub mesh_file: MeshFile,
    /// Whether to use the mesh's materials.
    pub mesh_use_embedded_materials: bool,
}

/// `visualization_msgs/Marker` constant `TRIANGLE_LIST`.
pub const MARKER_TRIANGLE_LIST: i32 = 11;

/// `diagnostic_msgs/KeyValue`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct KeyValue {
    /// Key.
    pub key: String,
    /// Value.
    pub value: String,
}

/// `diagnostic_msgs/DiagnosticStatus`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct DiagnosticStatus {
    /// `OK` 0, `WARN` 1, `ERROR` 2, `STALE` 3.
    pub level: u8,
    /// Component name.
    pub name: String,
    /// Human-readable summary.
    pub message: String,
    /// Hardware id.
    pub hardware_id: String,
    /// Values.
    pub values: Vec<KeyValue>,
}

/// `diagnostic_msgs/DiagnosticArray`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct DiagnosticArray {
    /// Stamp.
    pub header: Header,
    /// One status per component.
    pub status: Vec<DiagnosticStatus>,
}

/// `rosgraph_msgs/Clock`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Clock {
    /// Simulated time.
    pub clock: Time,
}

/// `edam_msgs/PseudoRgbd`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct PseudoRgbd {
    /// Stamp and camera frame, shared by all parts.
    pub header: Header,
    /// Colour.
    pub color: Image,
    /// `32FC1` depth in metres, NaN invalid.
    pub depth: Image,
    /// Camera.
    pub camera_info: CameraInfo,
    /// Depth network time, seconds.
    pub inference_duration_s: f32,
}

/// `edam_msgs/Keyframe`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct Keyframe {
    /// Stamp and map frame.
    pub header: Header,
    /// Keyframe number.
    pub keyframe_id: u32,
    /// Map epoch (incremented by resets).
    pub map_epoch: u32,
    /// `map_from_camera`.
    pub pose: PoseMsg,
    /// The pseudo-RGBD frame.
    pub frame: PseudoRgbd,
    /// [`Keyframe::STATUS_OK`], [`Keyframe::STATUS_DEGRADED`] or [`Keyframe::STATUS_REANCHORED`].
    pub status: u8,
}

impl Keyframe {
    /// Tracked normally.
    pub const STATUS_OK: u8 = 0;
    /// Tracked, but the tracker flagged the frame as degraded.
    pub const STATUS_DEGRADED: u8 = 1;
    /// Made on a lost frame: the pose is the motion model's guess, which anchors tracking but
    /// is not a measurement to fuse.
    pub const STATUS_REANCHORED: u8 = 2;
}

/// `edam_msgs/KeyframePose`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct KeyframePose {
    /// The keyframe ([`Keyframe::keyframe_id`]).
    pub keyframe_id: u32,
    /// `map_from_camera`.
    pub pose: PoseMsg,
}

/// `edam_msgs/KeyframePoses`: keyframe poses moved by the tracker's keyframe graph.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct KeyframePoses {
    /// Stamp (when the graph was optimised) and map frame.
    pub header: Header,
    /// Map epoch of the keyframes.
    pub map_epoch: u32,
    /// The moved keyframes' new poses.
    pub poses: Vec<KeyframePose>,
}

/// `edam_msgs/MeshChunk`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct MeshChunk {
    /// Stamp and map frame.
    pub header: Header,
    /// Region x index.
    pub chunk_x: i32,
    /// Region y index.
    pub chunk_y: i32,
    /// Region z index.
    pub chunk_z: i32,
    /// Region edge, metres.
    pub chunk_size_m: f32,
    /// Version.
    pub version: u32,
    /// Vertices, xyz triples, metres.
    pub vertices_m: Vec<f32>,
    /// Normals, xyz triples.
    pub normals: Vec<f32>,
    /// Colours, rgb triples.
    #[serde(with = "serde_bytes")]
    pub colors: Vec<u8>,
    /// Triangle index triples.
    pub triangles: Vec<u32>,
}

/// `edam_msgs/srv/SaveMap` request.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SaveMapRequest {
    /// Output folder (empty: the configured one).
    pub path: String,
    /// Also write the TSDF volume.
    pub include_volume: bool,
}

/// `edam_msgs/srv/SaveMap` response.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct SaveMapResponse {
    /// Whether it worked.
    pub success: bool,
    /// What happened.
    pub message: String,
    /// Files written.
    pub files: Vec<String>,
}

/// `edam_msgs/srv/ResetTracker` request: empty, which rosidl represents with one dummy byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ResetTrackerRequest {
    /// rosidl's placeholder member of empty messages.
    pub structure_needs_at_least_one_member: u8,
}

/// `edam_msgs/srv/ResetTracker` response.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct ResetTrackerResponse {
    /// Whether it worked.
    pub success: bool,
    /// What happened.
    pub message: String,
    /// The new map epoch.
    pub map_epoch: u32,
}
