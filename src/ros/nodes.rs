//! The node registry: every node of the set, once. `edam node NAME`, `edam launch` (which
//! nodes, their niceness, the start-up check of the params file) and the docs' list read it,
//! so a new node is one entry here and its module, not edits across the CLI and the launcher.

use serde::Serialize;
use serde::de::DeserializeOwned;

use super::RosError;
use super::context::NetworkSettings;
use super::params::ParamsFile;
use super::{depth_node, fusion_node, tracker_node};

/// One node of the set.
#[derive(Debug, Clone, Copy)]
pub struct NodeEntry {
    /// Its name: the ROS node `/edam/<name>` and its section of the params file.
    pub name: &'static str,
    /// One line on what it does.
    pub about: &'static str,
    /// The niceness `edam launch` gives it by default: the tracker, the latency-critical
    /// stage, runs at 0; the throughput stages may wait (measured: ARCHITECTURE.md,
    /// "Priorities").
    pub launch_nice: i32,
    /// Reads its section of a params file (over the defaults) and checks it: its effective
    /// parameters, or the error that names the bad one.
    pub check: fn(&ParamsFile) -> Result<serde_json::Value, RosError>,
    /// Runs it until SIGINT/SIGTERM: its section of the params file, the network settings,
    /// simulated time.
    pub run: fn(&ParamsFile, NetworkSettings, bool) -> Result<(), RosError>,
}

/// A node's configuration, as its section of the params file deserialises.
trait NodeConfig: Serialize + DeserializeOwned + Default {
    fn validate(&self) -> Result<(), RosError>;
}

impl NodeConfig for depth_node::DepthNodeConfig {
    fn validate(&self) -> Result<(), RosError> {
        Self::validate(self)
    }
}

impl NodeConfig for tracker_node::TrackerNodeConfig {
    fn validate(&self) -> Result<(), RosError> {
        Self::validate(self)
    }
}

impl NodeConfig for fusion_node::FusionNodeConfig {
    fn validate(&self) -> Result<(), RosError> {
        Self::validate(self)
    }
}

fn check<C: NodeConfig>(file: &ParamsFile, name: &str) -> Result<serde_json::Value, RosError> {
    let config: C = file.config_for(name)?;
    config.validate()?;
    serde_json::to_value(&config).map_err(|e| RosError::Param {
        node: name.into(),
        name: "(all)".into(),
        message: format!("cannot print the parameters: {e}"),
    })
}

/// Every node, in the order `edam launch` starts them.
pub const NODES: [NodeEntry; 3] = [
    NodeEntry {
        name: "depth",
        about: "camera images to pseudo-RGBD (the depth network, a depth topic, or stereo)",
        // Niced whole, its work too (`worker_nice`). Its loop at 0 (`--nice depth=0`) kept
        // the one-CPU overload test's depth coming, but the two-host lossy test tracked under
        // 60 % of its images in 2 of 4 fresh-clone runs that way (ARCHITECTURE.md, "The
        // depth node's loop and its work apart").
        launch_nice: 10,
        check: |f| check::<depth_node::DepthNodeConfig>(f, "depth"),
        // Each node's `run` validates its configuration: once per start.
        run: |f, net, sim| depth_node::run(f.config_for("depth")?, net, sim),
    },
    NodeEntry {
        name: "tracker",
        about: "photometric tracking against keyframes: poses, path, tf, keyframes",
        launch_nice: 0,
        check: |f| check::<tracker_node::TrackerNodeConfig>(f, "tracker"),
        run: |f, net, sim| tracker_node::run(f.config_for("tracker")?, net, sim),
    },
    NodeEntry {
        name: "fusion",
        about: "TSDF fusion of the keyframes: map chunks, mesh marker, snapshots",
        launch_nice: 10,
        check: |f| check::<fusion_node::FusionNodeConfig>(f, "fusion"),
        run: |f, net, sim| fusion_node::run(f.config_for("fusion")?, net, sim),
    },
];

/// The node called `name`, or an error that lists the names there are.
pub fn node(name: &str) -> Result<&'static NodeEntry, RosError> {
    NODES.iter().find(|n| n.name == name).ok_or_else(|| {
        RosError::Runtime(format!(
            "unknown node {name:?}: expected one of {}",
            names().join(", ")
        ))
    })
}

/// The nodes' names, in launch order.
pub fn names() -> Vec<&'static str> {
    NODES.iter().map(|n| n.name).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_node_checks_its_defaults_and_names_a_bad_parameter() {
        let defaults = ParamsFile::default();
        for n in &NODES {
            let json = (n.check)(&defaults).unwrap_or_else(|e| panic!("{}: {e}", n.name));
            assert!(
                json.as_object().is_some_and(|o| !o.is_empty()),
                "{}",
                n.name
            );
        }
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("p.yaml");
        std::fs::write(
            &path,
            "tracker:\n  ros__parameters:\n    status_period_s: -1.0\n",
        )
        .unwrap();
        let file = ParamsFile::read(&path).unwrap();
        let err = (node("tracker").unwrap().check)(&file)
            .unwrap_err()
            .to_string();
        assert!(err.contains("status_period_s"), "{err}");
        // The other nodes' sections are untouched by it.
        assert!((node("fusion").unwrap().check)(&file).is_ok());
    }

    #[test]
    fn an_unknown_node_is_an_error_listing_the_known_ones() {
        let err = node("mapper").unwrap_err().to_string();
        assert!(
            err.contains("\"mapper\"") && err.contains("depth, tracker, fusion"),
            "{err}"
        );
        assert_eq!(names(), ["depth", "tracker", "fusion"]);
    }
}
