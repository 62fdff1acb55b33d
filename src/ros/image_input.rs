//! Camera input of the depth and tracker nodes, raw or compressed, as `image_transport` offers
//! it: `sensor_msgs/Image` on `/endoscope/image_raw` (`raw`) or `sensor_msgs/CompressedImage`
//! on `/endoscope/image_raw/compressed` (`compressed`, JPEG or PNG). Both nodes subscribe
//! through [`subscribe`] and decode through [`CameraImage::decode`], so a compressed frame
//! becomes exactly the image a raw one would (decoding: [`crate::msgs::compressed`]).

use futures::{Stream, StreamExt};
use ros2_client::{MessageInfo, Node, QosProfile, ReadResult, Subscription};
use serde::{Deserialize, Serialize};

use super::RosError;
use super::topics;
use crate::image::Rgb8Image;
use crate::msgs::compressed::{check_compressed, rgb_from_compressed};
use crate::msgs::convert::{MsgError, check_colour_image, image_from_rgb, rgb_from_image};
use crate::msgs::{self, Header};

/// Which `image_transport` transport a node subscribes to (the `image_transport` parameter).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageTransport {
    /// `sensor_msgs/Image` on `/endoscope/image_raw`.
    #[default]
    Raw,
    /// `sensor_msgs/CompressedImage` (JPEG or PNG) on `/endoscope/image_raw/compressed`.
    Compressed,
}

impl ImageTransport {
    /// The topic this transport subscribes to.
    pub fn topic(self) -> &'static topics::TopicSpec {
        match self {
            Self::Raw => &topics::IMAGE,
            Self::Compressed => &topics::IMAGE_COMPRESSED,
        }
    }
}

/// The reliability a node asks of the camera (the `image_reliability` parameter).
///
/// `best_effort` (the default, ROS 2's sensor-data profile) matches every camera publisher,
/// best effort or reliable, but a frame with one lost datagram is lost: a raw 640x480 frame
/// is hundreds of datagrams on a 1500-byte link, so at 2 % packet loss almost no frame
/// arrives whole. `reliable` has the writer repair lost fragments (RTPS NACK_FRAG), at the
/// cost of a round trip per repair; it matches only reliable publishers (`edam replay
/// --reliable-images`, or a driver that publishes reliable, as rclcpp's default QoS does).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageReliability {
    /// Best effort, keep last 5.
    #[default]
    BestEffort,
    /// Reliable, keep last 5.
    Reliable,
}

impl ImageReliability {
    /// The camera QoS with this reliability.
    pub fn profile(self) -> QosProfile {
        match self {
            Self::BestEffort => topics::QosKind::Sensor.profile(),
            Self::Reliable => topics::QosKind::SensorReliable.profile(),
        }
    }
}

/// One camera frame as received, not yet decoded.
#[derive(Debug, Clone, PartialEq)]
pub enum CameraImage {
    /// A raw image.
    Raw(msgs::Image),
    /// A JPEG or PNG image.
    Compressed(msgs::CompressedImage),
}

impl CameraImage {
    /// Stamp and camera frame.
    pub fn header(&self) -> &Header {
        match self {
            Self::Raw(m) => &m.header,
            Self::Compressed(m) => &m.header,
        }
    }

    /// The topic it came on (for errors and logs).
    pub fn topic(&self) -> &'static str {
        match self {
            Self::Raw(_) => topics::IMAGE.name,
            Self::Compressed(_) => topics::IMAGE_COMPRESSED.name,
        }
    }

    /// A cheap check, without decoding the pixels: encoding and layout of a raw image; format,
    /// signature and header of a compressed one. For frames a busy node skips, so that a bad
    /// one is still counted as bad.
    pub fn check(&self) -> Result<(), MsgError> {
        match self {
            Self::Raw(m) => check_colour_image(m, topics::IMAGE.name),
            Self::Compressed(m) => check_compressed(m, topics::IMAGE_COMPRESSED.name).map(|_| ()),
        }
    }

    /// The colour image: the raw conversion, or the JPEG / PNG decoder.
    pub fn decode(&self) -> Result<Rgb8Image, MsgError> {
        match self {
            Self::Raw(m) => rgb_from_image(m, topics::IMAGE.name),
            Self::Compressed(m) => rgb_from_compressed(m, topics::IMAGE_COMPRESSED.name),
        }
    }

    /// The frame as a raw `sensor_msgs/Image` (for messages that carry the colour image, such
    /// as `/edam/depth`): a raw one as received, a compressed one as `rgb8` from `decoded`
    /// (what [`CameraImage::decode`] gave).
    pub fn to_raw(&self, decoded: &Rgb8Image) -> msgs::Image {
        match self {
            Self::Raw(m) => m.clone(),
            Self::Compressed(m) => image_from_rgb(decoded, &m.header),
        }
    }
}

/// A subscription to the camera on one transport.
pub enum ImageSubscription {
    /// `sensor_msgs/Image`.
    Raw(Subscription<msgs::Image>),
    /// `sensor_msgs/CompressedImage`.
    Compressed(Subscription<msgs::CompressedImage>),
}

/// Subscribes to the camera on `transport`, with the camera QoS at `reliability`.
pub fn subscribe(
    node: &mut Node,
    transport: ImageTransport,
    reliability: ImageReliability,
) -> Result<ImageSubscription, RosError> {
    let qos = reliability.profile();
    Ok(match transport {
        ImageTransport::Raw => {
            ImageSubscription::Raw(topics::subscription_with(node, &topics::IMAGE, &qos)?)
        }
        ImageTransport::Compressed => ImageSubscription::Compressed(topics::subscription_with(
            node,
            &topics::IMAGE_COMPRESSED,
            &qos,
        )?),
    })
}

impl ImageSubscription {
    /// The frames as they arrive (pin it before `select!`, as any `async_stream`).
    pub fn stream(&self) -> impl Stream<Item = ReadResult<(CameraImage, MessageInfo)>> + '_ {
        match self {
            Self::Raw(s) => s
                .async_stream()
                .map(|r| r.map(|(m, i)| (CameraImage::Raw(m), i)))
                .left_stream(),
            Self::Compressed(s) => s
                .async_stream()
                .map(|r| r.map(|(m, i)| (CameraImage::Compressed(m), i)))
                .right_stream(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::depth_node::DepthNodeConfig;
    use crate::ros::params::ParamsFile;
    use crate::ros::tracker_node::TrackerNodeConfig;

    #[test]
    fn image_reliability_is_read_by_both_nodes_and_sets_the_camera_qos() {
        let text = "depth:\n  ros__parameters:\n    image_reliability: reliable\n\
                    tracker:\n  ros__parameters:\n    image_reliability: reliable\n";
        let f = ParamsFile::parse(text, "p.yaml").unwrap();
        let d: DepthNodeConfig = f.config_for("depth").unwrap();
        let t: TrackerNodeConfig = f.config_for("tracker").unwrap();
        assert_eq!(d.image_reliability, ImageReliability::Reliable);
        assert_eq!(t.image_reliability, ImageReliability::Reliable);
        // The default is the sensor-data profile, which matches every camera.
        let plain: TrackerNodeConfig = f.config_for("other").unwrap();
        assert_eq!(plain.image_reliability, ImageReliability::BestEffort);
        assert!(matches!(
            ImageReliability::Reliable.profile().reliability,
            ros2_client::qos::Reliability::Reliable { .. }
        ));
        assert!(matches!(
            ImageReliability::BestEffort.profile().reliability,
            ros2_client::qos::Reliability::BestEffort
        ));
        // A wrong value is named, with the values allowed. (The error does not name the field:
        // serde's unknown-variant error carries no path, for every enum parameter.)
        let f = ParamsFile::parse(
            "tracker:\n  ros__parameters:\n    image_reliability: sometimes\n",
            "p.yaml",
        )
        .unwrap();
        let e = f
            .config_for::<TrackerNodeConfig>("tracker")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("sometimes") && e.contains("best_effort") && e.contains("p.yaml"),
            "{e}"
        );
    }
}
