//! The ROS 2 layer: the three nodes, their QoS, parameters, time, replay, record and launch.
//!
//! This is the only module that talks DDS (`ros2_client`, `rustdds`) or runs `tokio`. Every
//! node is thin glue around the pure stages in `tracking`, `fusion` and `depth`: it decodes
//! wire messages with the validating conversions of [`crate::msgs::convert`], calls the stage,
//! and encodes the result.

pub mod bag;
pub mod context;
pub mod depth_core;
pub mod depth_node;
pub mod diag;
pub mod fusion_node;
pub mod image_input;
pub mod launch;
pub mod nodes;
pub mod param_client;
pub mod params;
pub mod probe;
pub mod replay;
pub mod runtime;
pub mod security;
pub mod topics;
pub mod tracker_node;

use std::path::PathBuf;

/// Errors of the ROS 2 layer. Each names the topic, parameter, file or variable concerned.
#[derive(Debug, thiserror::Error)]
pub enum RosError {
    /// Creating a DDS entity failed.
    #[error("cannot create {what}: {message}")]
    Create {
        /// The entity (participant, node, topic `/x`, publisher, ...).
        what: String,
        /// The middleware's message.
        message: String,
    },
    /// Publishing failed.
    #[error("cannot publish on {topic}: {message}")]
    Publish {
        /// Topic name.
        topic: String,
        /// The middleware's message.
        message: String,
    },
    /// An environment variable has a value we cannot use.
    #[error("environment variable {name}={value:?}: expected {expected}")]
    Env {
        /// Variable name.
        name: &'static str,
        /// Its value.
        value: String,
        /// What would be accepted.
        expected: &'static str,
    },
    /// The parameter file cannot be read or parsed.
    #[error("parameter file {path}: {message}")]
    ParamsFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// A parameter value is not acceptable.
    #[error("node {node}: parameter {name}: {message}")]
    Param {
        /// Node name.
        node: String,
        /// Parameter name (dotted).
        name: String,
        /// What is wrong and what was expected.
        message: String,
    },
    /// Reading or writing a file.
    #[error(transparent)]
    Io(#[from] crate::io::IoError),
    /// A message that does not convert.
    #[error(transparent)]
    Msg(#[from] crate::msgs::convert::MsgError),
    /// The depth network.
    #[error(transparent)]
    Depth(#[from] crate::depth::DepthError),
    /// The tracker.
    #[error(transparent)]
    Tracking(#[from] crate::tracking::TrackingError),
    /// The fusion.
    #[error(transparent)]
    Fusion(#[from] crate::fusion::FusionError),
    /// DDS Security: variables, keystore or credentials.
    #[error(transparent)]
    Security(#[from] security::SecurityError),
    /// The async runtime or a signal handler.
    #[error("runtime: {0}")]
    Runtime(String),
}

impl RosError {
    /// A [`RosError::Create`] from any displayable middleware error.
    pub fn create(what: impl Into<String>, err: impl std::fmt::Display) -> Self {
        Self::Create {
            what: what.into(),
            message: err.to_string(),
        }
    }
}

/// An environment for `from_vars` constructors in tests: the given pairs, nothing else.
#[cfg(test)]
pub(crate) fn test_vars(pairs: &[(&str, &str)]) -> impl Fn(&str) -> Option<String> + use<> {
    let owned: Vec<(String, String)> = pairs
        .iter()
        .map(|(a, b)| (a.to_string(), b.to_string()))
        .collect();
    move |name| {
        owned
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.clone())
    }
}
