//! The node graph: topic names, their ROS types, their QoS (DESIGN.md's table), and the
//! `Message` impls of the wire types.

use std::marker::PhantomData;

use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{MessageTypeName, Name, Node, Publisher, QosProfile, Subscription};
use serde::Serialize;
use serde::de::DeserializeOwned;

use super::RosError;
use crate::msgs;

macro_rules! messages {
    ($($t:ty),* $(,)?) => { $(impl ros2_client::Message for $t {})* };
}
messages!(
    msgs::Header,
    msgs::Image,
    msgs::CompressedImage,
    msgs::CameraInfo,
    msgs::PoseStamped,
    msgs::TransformStamped,
    msgs::Path,
    msgs::TfMessage,
    msgs::Marker,
    msgs::DiagnosticArray,
    msgs::Clock,
    msgs::PseudoRgbd,
    msgs::Keyframe,
    msgs::KeyframePoses,
    msgs::MeshChunk,
    msgs::SaveMapRequest,
    msgs::SaveMapResponse,
    msgs::ResetTrackerRequest,
    msgs::ResetTrackerResponse,
);

/// One topic of the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TopicSpec {
    /// Absolute ROS name.
    pub name: &'static str,
    /// ROS package of the type.
    pub package: &'static str,
    /// Type name within the package.
    pub type_name: &'static str,
    /// Which QoS it uses.
    pub qos: QosKind,
}

impl TopicSpec {
    /// `pkg/msg/Type`, as rosbag2 writes it.
    pub fn full_type(&self) -> String {
        format!("{}/msg/{}", self.package, self.type_name)
    }
}

/// A topic of the graph tied to the Rust type of its messages: [`publisher`],
/// [`subscription`] and [`publish`] take a `Topic<M>` and infer `M` from it, so a node cannot
/// publish or subscribe with another message type than the topic's ROS type (a mismatch
/// compiled before, and failed only at run time, as undecodable samples on the other side).
/// It dereferences to its untyped [`TopicSpec`] (name, ROS type, QoS).
pub struct Topic<M> {
    /// The name, ROS type and QoS.
    pub spec: TopicSpec,
    _message: PhantomData<fn() -> M>,
}

impl<M> Topic<M> {
    const fn new(spec: TopicSpec) -> Self {
        Self {
            spec,
            _message: PhantomData,
        }
    }
}

// By hand: derived impls would require `M: Clone` / `M: Debug`.
impl<M> Clone for Topic<M> {
    fn clone(&self) -> Self {
        *self
    }
}

impl<M> Copy for Topic<M> {}

impl<M> std::fmt::Debug for Topic<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Topic({} {})", self.spec.name, self.spec.full_type())
    }
}

impl<M> std::ops::Deref for Topic<M> {
    type Target = TopicSpec;
    fn deref(&self) -> &TopicSpec {
        &self.spec
    }
}

/// History depth of `/edam/map_chunk` ([`QosKind::MapChunk`]): the chunk writer holds at most
/// this many of the newest chunk messages.
pub const MAP_CHUNK_DEPTH: usize = 256;

/// The QoS classes of the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum QosKind {
    /// Camera streams: best effort, keep last 5 (a late frame is worthless).
    Sensor,
    /// Camera streams over a lossy link: reliable, keep last 5 (lost fragments repaired; see
    /// [`super::image_input::ImageReliability`]). Only where asked for.
    SensorReliable,
    /// Latched state (camera info, path, marker): reliable, transient local, keep last 1.
    Latched,
    /// Pseudo-RGBD: reliable, keep last 2 (the tracker wants the newest).
    Depth,
    /// Poses: best effort, keep last 10.
    Pose,
    /// `/tf`: reliable, keep last 100 (tf2's default).
    Tf,
    /// Keyframes: reliable, keep last 64 (bounded; the fusion node counts gaps by id).
    Keyframe,
    /// Keyframe pose updates: reliable, keep last 16 (each lists every keyframe moved since
    /// its last update, so a newer message supersedes what an older one said).
    KeyframePoses,
    /// Map chunks: reliable, transient local, keep last 256 (late viewers get recent chunks).
    MapChunk,
    /// Diagnostics: reliable, keep last 10.
    Status,
    /// `/clock`: best effort, keep last 1.
    Clock,
    /// Requests (`/edam/depth_wanted`): reliable, keep last 1 (only the newest matters).
    Request,
}

impl QosKind {
    /// The profile.
    pub fn profile(self) -> QosProfile {
        let reliable = Reliability::Reliable {
            when_full: WhenFull::DEFAULT,
        };
        let base = QosProfile::subscription_default();
        let (reliability, durability, depth) = match self {
            Self::Sensor => (Reliability::BestEffort, Durability::Volatile, 5),
            Self::SensorReliable => (reliable, Durability::Volatile, 5),
            Self::Latched => (reliable, Durability::TransientLocal, 1),
            Self::Depth => (reliable, Durability::Volatile, 2),
            Self::Pose => (Reliability::BestEffort, Durability::Volatile, 10),
            Self::Tf => (reliable, Durability::Volatile, 100),
            Self::Keyframe => (reliable, Durability::Volatile, 64),
            Self::KeyframePoses => (reliable, Durability::Volatile, 16),
            Self::MapChunk => (reliable, Durability::TransientLocal, MAP_CHUNK_DEPTH),
            Self::Status => (reliable, Durability::Volatile, 10),
            Self::Clock => (Reliability::BestEffort, Durability::Volatile, 1),
            Self::Request => (reliable, Durability::Volatile, 1),
        };
        base.reliability(reliability)
            .durability(durability)
            .history(History::KeepLast { depth })
    }
}

macro_rules! topic {
    ($id:ident, $msg:ty, $name:expr, $pkg:expr, $ty:expr, $qos:ident, $doc:expr) => {
        #[doc = $doc]
        pub const $id: Topic<$msg> = Topic::new(TopicSpec {
            name: $name,
            package: $pkg,
            type_name: $ty,
            qos: QosKind::$qos,
        });
    };
}
topic!(
    IMAGE,
    msgs::Image,
    "/endoscope/image_raw",
    "sensor_msgs",
    "Image",
    Sensor,
    "Camera frames (`rgb8`, `bgr8`, `mono8`)."
);
topic!(
    IMAGE_COMPRESSED,
    msgs::CompressedImage,
    "/endoscope/image_raw/compressed",
    "sensor_msgs",
    "CompressedImage",
    Sensor,
    "Camera frames on `image_transport`'s `compressed` transport (JPEG or PNG)."
);
topic!(
    CAMERA_INFO,
    msgs::CameraInfo,
    "/endoscope/camera_info",
    "sensor_msgs",
    "CameraInfo",
    Latched,
    "The camera."
);
topic!(
    IMAGE_RIGHT,
    msgs::Image,
    "/endoscope/right/image_raw",
    "sensor_msgs",
    "Image",
    Sensor,
    "The right view of a rectified stereo scope (same stamps as `/endoscope/image_raw`, the left); the depth node's `stereo` source."
);
topic!(
    CAMERA_INFO_RIGHT,
    msgs::CameraInfo,
    "/endoscope/right/camera_info",
    "sensor_msgs",
    "CameraInfo",
    Latched,
    "The right camera: `P[3] = Tx = -fx * baseline` gives the baseline, as `stereo_image_proc` reads it."
);
topic!(
    SENSOR_DEPTH,
    msgs::Image,
    "/endoscope/depth",
    "sensor_msgs",
    "Image",
    Sensor,
    "Depth from a sensor (stereo scope) or ground truth, `32FC1` metres; the depth node's `topic` source."
);
topic!(
    DEPTH,
    msgs::PseudoRgbd,
    "/edam/depth",
    "edam_msgs",
    "PseudoRgbd",
    Depth,
    "Colour + depth + camera of one frame."
);
topic!(
    DEPTH_IMAGE,
    msgs::Image,
    "/edam/depth_image",
    "sensor_msgs",
    "Image",
    Sensor,
    "The depth node's depth, `32FC1` metres, NaN invalid (REP 118), for rviz2's image panel; published only while subscribed."
);
topic!(
    DEPTH_WANTED,
    msgs::Header,
    "/edam/depth_wanted",
    "std_msgs",
    "Header",
    Request,
    "The tracker asks for one depth frame (it wants a keyframe); stamp: its newest frame."
);
topic!(
    POSE,
    msgs::PoseStamped,
    "/edam/pose",
    "geometry_msgs",
    "PoseStamped",
    Pose,
    "`map_from_camera` per tracked frame."
);
topic!(
    PATH,
    msgs::Path,
    "/edam/path",
    "nav_msgs",
    "Path",
    Latched,
    "The trajectory so far (bounded)."
);
topic!(
    TF,
    msgs::TfMessage,
    "/tf",
    "tf2_msgs",
    "TFMessage",
    Tf,
    "`map -> endoscope_optical`."
);
topic!(
    KEYFRAME,
    msgs::Keyframe,
    "/edam/keyframe",
    "edam_msgs",
    "Keyframe",
    Keyframe,
    "Keyframes for the fusion."
);
topic!(
    KEYFRAME_POSES,
    msgs::KeyframePoses,
    "/edam/keyframe_poses",
    "edam_msgs",
    "KeyframePoses",
    KeyframePoses,
    "Keyframe poses moved by the tracker's keyframe graph (drift correction)."
);
topic!(
    MAP_CHUNK,
    msgs::MeshChunk,
    "/edam/map_chunk",
    "edam_msgs",
    "MeshChunk",
    MapChunk,
    "Re-meshed map regions."
);
topic!(
    MESH_MARKER,
    msgs::Marker,
    "/edam/mesh_marker",
    "visualization_msgs",
    "Marker",
    Latched,
    "The whole mesh as a `TRIANGLE_LIST` for rviz2."
);
topic!(
    STATUS,
    msgs::DiagnosticArray,
    "/edam/status",
    "diagnostic_msgs",
    "DiagnosticArray",
    Status,
    "Rates, latencies, drops, status."
);
topic!(
    CLOCK,
    msgs::Clock,
    "/clock",
    "rosgraph_msgs",
    "Clock",
    Clock,
    "Simulated time during replay."
);

/// Every topic above.
pub const ALL: [TopicSpec; 18] = [
    IMAGE.spec,
    IMAGE_COMPRESSED.spec,
    CAMERA_INFO.spec,
    IMAGE_RIGHT.spec,
    CAMERA_INFO_RIGHT.spec,
    SENSOR_DEPTH.spec,
    DEPTH.spec,
    DEPTH_IMAGE.spec,
    DEPTH_WANTED.spec,
    POSE.spec,
    PATH.spec,
    TF.spec,
    KEYFRAME.spec,
    KEYFRAME_POSES.spec,
    MAP_CHUNK.spec,
    MESH_MARKER.spec,
    STATUS.spec,
    CLOCK.spec,
];

fn topic_of(node: &mut Node, spec: &TopicSpec) -> Result<rustdds::Topic, RosError> {
    let (ns, base) = match spec.name.rsplit_once('/') {
        Some(("", base)) => ("/", base),
        Some((ns, base)) => (ns, base),
        None => ("/", spec.name),
    };
    let name = Name::new(ns, base)
        .map_err(|e| RosError::create(format!("topic name {}", spec.name), e))?;
    node.create_topic(
        &name,
        MessageTypeName::new(spec.package, spec.type_name),
        &spec.qos.profile(),
    )
    .map_err(|e| RosError::create(format!("topic {}", spec.name), e))
}

/// A publisher on `spec` with its QoS.
pub fn publisher<M: Serialize>(node: &mut Node, spec: &Topic<M>) -> Result<Publisher<M>, RosError> {
    publisher_with(node, spec, &spec.qos.profile())
}

/// A publisher on `spec` with another QoS than its own (the camera's reliability).
pub fn publisher_with<M: Serialize>(
    node: &mut Node,
    spec: &Topic<M>,
    qos: &QosProfile,
) -> Result<Publisher<M>, RosError> {
    let topic = topic_of(node, spec)?;
    node.create_publisher(&topic, Some(qos.clone()))
        .map_err(|e| RosError::create(format!("publisher on {}", spec.name), e))
}

/// A subscription on `spec` with its QoS.
pub fn subscription<M: DeserializeOwned + 'static>(
    node: &mut Node,
    spec: &Topic<M>,
) -> Result<Subscription<M>, RosError> {
    subscription_with(node, spec, &spec.qos.profile())
}

/// A subscription on `spec` with another QoS than its own (the camera's reliability).
pub fn subscription_with<M: DeserializeOwned + 'static>(
    node: &mut Node,
    spec: &Topic<M>,
    qos: &QosProfile,
) -> Result<Subscription<M>, RosError> {
    let topic = topic_of(node, spec)?;
    node.create_subscription(&topic, Some(qos.clone()))
        .map_err(|e| RosError::create(format!("subscription on {}", spec.name), e))
}

/// A service server `/edam/<name>` of `edam_msgs/srv/<type_name>` (enhanced mapping, the
/// default publisher QoS both ways).
pub fn server<Req, Resp>(
    node: &mut Node,
    name: &str,
    type_name: &str,
) -> Result<ros2_client::Server<Req, Resp>, RosError>
where
    Req: ros2_client::Message + Clone + 'static,
    Resp: ros2_client::Message + 'static,
{
    let what = format!("service /edam/{name}");
    let service_name = Name::new("/edam", name).map_err(|e| RosError::create(&what, e))?;
    let qos = QosProfile::publisher_default();
    node.create_server::<Req, Resp>(
        ros2_client::ServiceMapping::Enhanced,
        &service_name,
        &ros2_client::ServiceTypeName::new("edam_msgs", type_name),
        qos.clone(),
        qos,
    )
    .map_err(|e| RosError::create(what, e))
}

/// Whether a subscription is matched to `p` now (from the node's discovery graph).
///
/// Large messages are only built and published when this holds: RustDDS 0.15.1 frees a
/// reliable writer's samples only once every matched reader has acknowledged them, and with
/// no matched reader at all it counts them as unacknowledged, keeping up to 8192 samples.
/// Measured here: the fusion node's 36 MB mesh marker, published every second with no rviz2
/// listening, grew the process to 4.8 GB in two minutes (630 MB with the marker off). For a
/// volatile topic, not publishing to nobody changes nothing a subscriber can see.
pub fn has_subscribers<M: Serialize>(p: &Publisher<M>, node: &Node) -> bool {
    p.get_subscription_count(node) > 0
}

/// Publishes, mapping the error to one that names the topic.
pub fn publish<M: Serialize>(p: &Publisher<M>, spec: &Topic<M>, msg: M) -> Result<(), RosError> {
    p.publish(msg).map_err(|e| RosError::Publish {
        topic: spec.name.to_string(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Rust type a topic is tied to is the struct of its ROS type (`sensor_msgs/Image` is
    /// `msgs::Image`): the table's names and the types cannot drift apart.
    #[test]
    fn every_topic_is_typed_with_the_struct_of_its_ros_type() {
        fn rust_name<M>(_: &Topic<M>) -> &'static str {
            let full = std::any::type_name::<M>();
            full.rsplit("::").next().unwrap_or(full)
        }
        let typed = [
            (IMAGE.spec, rust_name(&IMAGE)),
            (IMAGE_COMPRESSED.spec, rust_name(&IMAGE_COMPRESSED)),
            (CAMERA_INFO.spec, rust_name(&CAMERA_INFO)),
            (IMAGE_RIGHT.spec, rust_name(&IMAGE_RIGHT)),
            (CAMERA_INFO_RIGHT.spec, rust_name(&CAMERA_INFO_RIGHT)),
            (SENSOR_DEPTH.spec, rust_name(&SENSOR_DEPTH)),
            (DEPTH.spec, rust_name(&DEPTH)),
            (DEPTH_IMAGE.spec, rust_name(&DEPTH_IMAGE)),
            (DEPTH_WANTED.spec, rust_name(&DEPTH_WANTED)),
            (POSE.spec, rust_name(&POSE)),
            (PATH.spec, rust_name(&PATH)),
            (TF.spec, rust_name(&TF)),
            (KEYFRAME.spec, rust_name(&KEYFRAME)),
            (KEYFRAME_POSES.spec, rust_name(&KEYFRAME_POSES)),
            (MAP_CHUNK.spec, rust_name(&MAP_CHUNK)),
            (MESH_MARKER.spec, rust_name(&MESH_MARKER)),
            (STATUS.spec, rust_name(&STATUS)),
            (CLOCK.spec, rust_name(&CLOCK)),
        ];
        assert_eq!(typed.len(), ALL.len());
        for ((spec, rust), listed) in typed.iter().zip(ALL.iter()) {
            assert_eq!(spec, listed, "ALL lists the topics in this order");
            // tf2's `TFMessage` is `TfMessage` in Rust's naming.
            assert!(
                spec.type_name.eq_ignore_ascii_case(rust),
                "{}: ROS type {} but Rust type {rust}",
                spec.name,
                spec.full_type()
            );
        }
    }
}
