//! DDS Security as SROS2 does it: the `ROS_SECURITY_*` variables, the keystore layout of
//! `ros2 security`, the per-node permissions and the governance edam uses.
//!
//! A participant is secured when `ROS_SECURITY_ENABLE=true`: its credentials are the enclave
//! `ROS_SECURITY_ENCLAVE_OVERRIDE` (default `/edam/<node name>`) of the keystore
//! `ROS_SECURITY_KEYSTORE`, i.e. the folder `<keystore>/enclaves/edam/<node>/` with the files
//! that `ros2 security create_enclave` writes. With `ROS_SECURITY_STRATEGY=Enforce` a node whose
//! credentials are missing or invalid refuses to start, naming the file; otherwise (rcl's
//! Permissive) it warns and joins without security.
//!
//! The credentials are checked here before RustDDS sees them ([`check_enclave`]): RustDDS 0.15.1
//! verifies signatures but not certificate validity dates, and its errors name no file.
//!
//! The governance ([`governance_xml`]) encrypts discovery, liveliness and every submessage of
//! every topic (`metadata_protection_kind` ENCRYPT), and leaves payload protection off
//! (`data_protection_kind` NONE): with payload protection RustDDS 0.15.1 delivers no sample
//! larger than one datagram (no image arrives), while submessage encryption protects the same
//! bytes (the whole DATA / DATA_FRAG submessage, payload included) and delivers them.

#[cfg(feature = "security")]
pub mod keystore;

use std::path::{Path, PathBuf};

use super::topics::{self, TopicSpec};

/// `ROS_SECURITY_ENABLE`: `true` secures every participant of the process.
pub const ENABLE_VAR: &str = "ROS_SECURITY_ENABLE";
/// `ROS_SECURITY_STRATEGY`: `Enforce` makes missing or invalid credentials fatal.
pub const STRATEGY_VAR: &str = "ROS_SECURITY_STRATEGY";
/// `ROS_SECURITY_KEYSTORE`: the keystore folder (`public/`, `private/`, `enclaves/`).
pub const KEYSTORE_VAR: &str = "ROS_SECURITY_KEYSTORE";
/// `ROS_SECURITY_ENCLAVE_OVERRIDE`: the enclave of every node of the process.
pub const ENCLAVE_OVERRIDE_VAR: &str = "ROS_SECURITY_ENCLAVE_OVERRIDE";

/// The files of an enclave that DDS Security reads (the names rmw_dds_common uses), and what
/// each is, for error messages.
pub const ENCLAVE_FILES: [(&str, &str); 6] = [
    ("identity_ca.cert.pem", "the identity CA certificate"),
    ("cert.pem", "this enclave's identity certificate"),
    ("key.pem", "this enclave's private key"),
    ("permissions_ca.cert.pem", "the permissions CA certificate"),
    ("governance.p7s", "the signed governance document"),
    (
        "permissions.p7s",
        "this enclave's signed permissions document",
    ),
];

/// Errors of DDS Security set-up. Each names the variable, file or enclave concerned.
#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    /// A `ROS_SECURITY_*` variable has a value we do not understand.
    #[error("environment variable {name}={value:?}: expected {expected}")]
    Env {
        /// Variable name.
        name: &'static str,
        /// Its value.
        value: String,
        /// What would be accepted.
        expected: &'static str,
    },
    /// Security is enabled but no keystore is named.
    #[error(
        "{ENABLE_VAR}=true but {KEYSTORE_VAR} is not set: point it at a keystore \
         (`edam security keystore create DIR`)"
    )]
    NoKeystore,
    /// An enclave name that is not a ROS name.
    #[error(
        "enclave {enclave:?}: expected an absolute ROS name such as /edam/tracker \
         (letters, digits and _ between slashes)"
    )]
    EnclaveName {
        /// The name given.
        enclave: String,
    },
    /// A credential file is missing, unreadable or invalid.
    #[error("enclave {enclave}: {}: {what}", path.display())]
    File {
        /// The enclave.
        enclave: String,
        /// The file.
        path: PathBuf,
        /// What is wrong, and what was expected.
        what: String,
    },
    /// RustDDS refused credentials that passed our own checks.
    #[error("enclave {enclave}: DDS Security refused the credentials in {}: {reason}", dir.display())]
    Refused {
        /// The enclave.
        enclave: String,
        /// Its folder.
        dir: PathBuf,
        /// RustDDS's message.
        reason: String,
    },
    /// Security was asked for, but this binary was built without it.
    #[error(
        "{ENABLE_VAR}=true, but this edam was built without DDS Security: rebuild with \
         `cargo build --release --features security` (needs libssl-dev and pkg-config)"
    )]
    NotBuilt,
    /// Creating a keystore or an enclave failed.
    #[error("{}: {what}", path.display())]
    Keystore {
        /// The file or folder.
        path: PathBuf,
        /// What went wrong.
        what: String,
    },
}

/// What the `ROS_SECURITY_*` variables ask for.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct SecuritySettings {
    /// `ROS_SECURITY_ENABLE=true`.
    pub enabled: bool,
    /// `ROS_SECURITY_STRATEGY=Enforce` (else Permissive).
    pub enforce: bool,
    /// `ROS_SECURITY_KEYSTORE`.
    pub keystore: Option<PathBuf>,
    /// `ROS_SECURITY_ENCLAVE_OVERRIDE`.
    pub enclave_override: Option<String>,
}

impl SecuritySettings {
    /// From the process environment.
    pub fn from_env() -> Result<Self, SecurityError> {
        Self::from_vars(|name| std::env::var(name).ok())
    }

    /// From a custom variable lookup (for tests).
    ///
    /// rcl compares `ROS_SECURITY_ENABLE` with `true` and `ROS_SECURITY_STRATEGY` with
    /// `Enforce` exactly and treats anything else as off / Permissive. A hospital installation
    /// that wrote `TRUE` or `enforce` would then run unprotected without a word, so any value
    /// other than those rcl reads (or `false` / `Permissive`, or empty) is refused here.
    pub fn from_vars(get: impl Fn(&str) -> Option<String>) -> Result<Self, SecurityError> {
        let nonempty = |name: &str| get(name).filter(|v| !v.trim().is_empty());
        let enabled = match nonempty(ENABLE_VAR) {
            None => false,
            Some(v) => match v.trim() {
                "true" => true,
                "false" => false,
                _ => {
                    return Err(SecurityError::Env {
                        name: ENABLE_VAR,
                        value: v,
                        expected: "true or false (lower case, as rcl reads it)",
                    });
                }
            },
        };
        let enforce = match nonempty(STRATEGY_VAR) {
            None => false,
            Some(v) => match v.trim() {
                "Enforce" => true,
                "Permissive" => false,
                _ => {
                    return Err(SecurityError::Env {
                        name: STRATEGY_VAR,
                        value: v,
                        expected: "Enforce or Permissive (this spelling, as rcl reads it)",
                    });
                }
            },
        };
        let keystore = nonempty(KEYSTORE_VAR).map(PathBuf::from);
        let enclave_override = nonempty(ENCLAVE_OVERRIDE_VAR).map(|v| v.trim().to_string());
        if let Some(e) = &enclave_override {
            enclave_dir_name(e)?;
        }
        Ok(Self {
            enabled,
            enforce,
            keystore,
            enclave_override,
        })
    }

    /// Secured and enforced with `keystore` (what `edam bench pipeline --security` gives its
    /// children).
    pub fn enforced(keystore: &Path) -> Self {
        Self {
            enabled: true,
            enforce: true,
            keystore: Some(keystore.to_path_buf()),
            enclave_override: None,
        }
    }

    /// The enclave of node `node_name` (no namespace): the override, else `/edam/<node>`.
    pub fn enclave_for(&self, node_name: &str) -> String {
        self.enclave_override
            .clone()
            .unwrap_or_else(|| format!("/edam/{node_name}"))
    }

    /// The environment variables that give a child process these settings (all four, so that
    /// the child does not inherit other values from this process).
    pub fn to_env(&self) -> Vec<(&'static str, String)> {
        vec![
            (
                ENABLE_VAR,
                if self.enabled { "true" } else { "false" }.into(),
            ),
            (
                STRATEGY_VAR,
                if self.enforce {
                    "Enforce"
                } else {
                    "Permissive"
                }
                .into(),
            ),
            (
                KEYSTORE_VAR,
                self.keystore
                    .as_ref()
                    .map(|p| p.display().to_string())
                    .unwrap_or_default(),
            ),
            (
                ENCLAVE_OVERRIDE_VAR,
                self.enclave_override.clone().unwrap_or_default(),
            ),
        ]
    }
}

/// `/edam/tracker` -> `edam/tracker` (the folder under `enclaves/`), refusing anything that is
/// not an absolute ROS name (so that no `..` or empty token can leave the keystore).
pub fn enclave_dir_name(enclave: &str) -> Result<&str, SecurityError> {
    let bad = || SecurityError::EnclaveName {
        enclave: enclave.to_string(),
    };
    let rel = enclave.strip_prefix('/').ok_or_else(bad)?;
    if rel.is_empty()
        || !rel.split('/').all(|t| {
            !t.is_empty()
                && t.chars().all(|c| c.is_ascii_alphanumeric() || c == '_')
                && !t.starts_with(|c: char| c.is_ascii_digit())
        })
    {
        return Err(bad());
    }
    Ok(rel)
}

/// The folder of `enclave` in `keystore`.
pub fn enclave_dir(keystore: &Path, enclave: &str) -> Result<PathBuf, SecurityError> {
    Ok(keystore.join("enclaves").join(enclave_dir_name(enclave)?))
}

/// How a participant is to be created.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ParticipantSecurity {
    /// Plain DDS.
    Plain,
    /// DDS Security with the enclave in `dir` (checked by [`check_enclave`]).
    Secure {
        /// The enclave name.
        enclave: String,
        /// Its folder.
        dir: PathBuf,
        /// Whether a refusal must stop the node (else it warns and runs plain).
        enforce: bool,
    },
}

/// Decides how node `node_name` joins DDS: plain when security is off; secured with its
/// enclave when the credentials pass [`check_enclave`]; an error under Enforce when they do
/// not; plain with a warning under Permissive when they do not.
pub fn resolve(
    settings: &SecuritySettings,
    node_name: &str,
) -> Result<ParticipantSecurity, SecurityError> {
    if !settings.enabled {
        return Ok(ParticipantSecurity::Plain);
    }
    let enclave = settings.enclave_for(node_name);
    let checked = (|| {
        if !cfg!(feature = "security") {
            return Err(SecurityError::NotBuilt);
        }
        let keystore = settings
            .keystore
            .as_ref()
            .ok_or(SecurityError::NoKeystore)?;
        let dir = enclave_dir(keystore, &enclave)?;
        check_enclave(&enclave, &dir, unix_now())?;
        Ok(dir)
    })();
    match checked {
        Ok(dir) => Ok(ParticipantSecurity::Secure {
            enclave,
            dir,
            enforce: settings.enforce,
        }),
        Err(e) if settings.enforce => Err(e),
        Err(e) => {
            tracing::warn!(
                "DDS Security NOT active for node {node_name} ({STRATEGY_VAR} is not Enforce, \
                 so it runs unprotected): {e}"
            );
            Ok(ParticipantSecurity::Plain)
        }
    }
}

/// Seconds since the Unix epoch.
pub fn unix_now() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0)
}

/// Checks the credentials in enclave folder `dir` at time `now` (Unix seconds): every file
/// is there; the certificates are PEM X.509 and valid at `now`; `cert.pem` was issued by
/// `identity_ca.cert.pem`; `key.pem` is its key; both documents are S/MIME signed by
/// `permissions_ca.cert.pem`; the permissions' validity contains `now`.
#[cfg(feature = "security")]
pub fn check_enclave(enclave: &str, dir: &Path, now: i64) -> Result<(), SecurityError> {
    keystore::check_enclave(enclave, dir, now)
}

/// Without the `security` feature there is nothing to check with.
#[cfg(not(feature = "security"))]
pub fn check_enclave(_enclave: &str, _dir: &Path, _now: i64) -> Result<(), SecurityError> {
    Err(SecurityError::NotBuilt)
}

/// The DDS topics a participant may publish and subscribe to (DDS names: `rt/...`,
/// `rq/...Request`, `rr/...Reply`, `ros_discovery_info`).
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct TopicPolicy {
    /// Topics it may write.
    pub publish: Vec<String>,
    /// Topics it may read.
    pub subscribe: Vec<String>,
}

/// The DDS name of ROS topic `name` (`/edam/pose` -> `rt/edam/pose`).
pub fn dds_topic(name: &str) -> String {
    format!("rt/{}", name.trim_start_matches('/'))
}

/// The parameter services every ros2-client node with parameter services serves.
const PARAMETER_SERVICES: [&str; 6] = [
    "describe_parameters",
    "get_parameter_types",
    "get_parameters",
    "list_parameters",
    "set_parameters",
    "set_parameters_atomically",
];

impl TopicPolicy {
    /// What every ros2-client participant needs: the graph (`ros_discovery_info`, both ways),
    /// `rosout` and `parameter_events` (written by every node), `/clock` (read by every
    /// node's spinner), and node `/edam/<node>`'s own parameter services (every ros2-client
    /// node serves them, as rcl nodes do).
    fn base(node: &str) -> Self {
        Self {
            publish: vec![
                "ros_discovery_info".into(),
                dds_topic("/parameter_events"),
                dds_topic("/rosout"),
            ],
            subscribe: vec!["ros_discovery_info".into(), dds_topic("/clock")],
        }
        .parameter_server(node)
    }

    fn publishes(mut self, specs: &[TopicSpec]) -> Self {
        self.publish.extend(specs.iter().map(|s| dds_topic(s.name)));
        self
    }

    fn subscribes(mut self, specs: &[TopicSpec]) -> Self {
        self.subscribe
            .extend(specs.iter().map(|s| dds_topic(s.name)));
        self
    }

    /// Serves service `service` (absolute ROS name): reads its requests, writes its replies.
    fn serves(mut self, service: &str) -> Self {
        let s = service.trim_start_matches('/');
        self.subscribe.push(format!("rq/{s}Request"));
        self.publish.push(format!("rr/{s}Reply"));
        self
    }

    /// Calls service `service`: writes requests, reads replies.
    fn calls(mut self, service: &str) -> Self {
        let s = service.trim_start_matches('/');
        self.publish.push(format!("rq/{s}Request"));
        self.subscribe.push(format!("rr/{s}Reply"));
        self
    }

    fn parameter_server(mut self, node: &str) -> Self {
        for p in PARAMETER_SERVICES {
            self = self.serves(&format!("/edam/{node}/{p}"));
        }
        self
    }

    /// A participant that only talks on `publish` / `subscribe` (ROS topic names) besides
    /// what every participant needs, for nodes `/edam/<n>` of `nodes` (their parameter
    /// services): for viewers and other tools outside edam.
    pub fn custom(nodes: &[String], publish: &[String], subscribe: &[String]) -> Self {
        let mut p = Self::base(nodes.first().map_or("", String::as_str));
        for n in nodes.iter().skip(1) {
            p = p.parameter_server(n);
        }
        if nodes.is_empty() {
            p.publish.retain(|t| !t.starts_with("rr/"));
            p.subscribe.retain(|t| !t.starts_with("rq/"));
        }
        p.publish.extend(publish.iter().map(|t| dds_topic(t)));
        p.subscribe.extend(subscribe.iter().map(|t| dds_topic(t)));
        p.normalised()
    }

    fn normalised(mut self) -> Self {
        self.publish.sort();
        self.publish.dedup();
        self.subscribe.sort();
        self.subscribe.dedup();
        self
    }

    /// The policy of edam's participant `node` (the name `NodeRuntime::start` gets): exactly
    /// the topics and services it uses (`src/ros/*_node.rs`, `replay.rs`, `bag.rs`,
    /// `probe.rs`, `param_client.rs`); `None` for a name edam does not use.
    pub fn for_node(node: &str) -> Option<Self> {
        use topics::*;
        let p = Self::base(node);
        let p = match node {
            "depth" => p
                .subscribes(&[
                    IMAGE.spec,
                    IMAGE_COMPRESSED.spec,
                    CAMERA_INFO.spec,
                    IMAGE_RIGHT.spec,
                    CAMERA_INFO_RIGHT.spec,
                    SENSOR_DEPTH.spec,
                    DEPTH_WANTED.spec,
                ])
                .publishes(&[DEPTH.spec, DEPTH_IMAGE.spec, STATUS.spec]),
            "tracker" => p
                .subscribes(&[
                    IMAGE.spec,
                    IMAGE_COMPRESSED.spec,
                    CAMERA_INFO.spec,
                    DEPTH.spec,
                ])
                .publishes(&[
                    POSE.spec,
                    PATH.spec,
                    TF.spec,
                    KEYFRAME.spec,
                    KEYFRAME_POSES.spec,
                    STATUS.spec,
                    DEPTH_WANTED.spec,
                ])
                .serves("/edam/reset_tracker"),
            "fusion" => p
                .subscribes(&[KEYFRAME.spec, KEYFRAME_POSES.spec])
                .publishes(&[MAP_CHUNK.spec, MESH_MARKER.spec, STATUS.spec])
                .serves("/edam/save_map"),
            // The camera: `edam replay` of a dataset or of a bag. A bag player may publish
            // only what a camera publishes, not poses or maps in another node's name.
            "replay" => p.publishes(&[
                IMAGE.spec,
                IMAGE_COMPRESSED.spec,
                CAMERA_INFO.spec,
                IMAGE_RIGHT.spec,
                CAMERA_INFO_RIGHT.spec,
                SENSOR_DEPTH.spec,
                CLOCK.spec,
            ]),
            "record" => p.subscribes(&topics::ALL),
            "probe" => p.subscribes(&[POSE.spec, MAP_CHUNK.spec, STATUS.spec]),
            "stalled_viewer" => p.subscribes(&[
                POSE.spec,
                PATH.spec,
                TF.spec,
                DEPTH.spec,
                KEYFRAME.spec,
                KEYFRAME_POSES.spec,
                MAP_CHUNK.spec,
                MESH_MARKER.spec,
                STATUS.spec,
            ]),
            "param_client" => {
                let mut p = p;
                for n in super::nodes::names() {
                    for s in PARAMETER_SERVICES {
                        p = p.calls(&format!("/edam/{n}/{s}"));
                    }
                }
                p
            }
            _ => return None,
        };
        Some(p.normalised())
    }
}

/// The participants `edam security keystore create` makes enclaves for.
pub const EDAM_NODES: [&str; 8] = [
    "depth",
    "tracker",
    "fusion",
    "replay",
    "record",
    "probe",
    "stalled_viewer",
    "param_client",
];

fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

/// The governance document: every domain (0-232), no unauthenticated participant, join
/// access control, discovery and liveliness encrypted; for every topic, discovery and
/// liveliness protection, read and write access control, submessages (metadata) encrypted,
/// payload (data) unprotected: see the module documentation for why.
pub fn governance_xml() -> String {
    r#"<?xml version="1.0" encoding="UTF-8"?>
<!-- edam's DDS Security governance (edam security keystore create). Submessage protection
     ENCRYPT protects every DATA / DATA_FRAG submessage, payload included. Payload protection
     (data_protection_kind) stays NONE: with it RustDDS 0.15.1 delivered no sample larger than
     one datagram (0 of 30 images), see edam's README "Security". -->
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_governance.xsd">
  <domain_access_rules>
    <domain_rule>
      <domains>
        <id_range>
          <min>0</min>
          <max>232</max>
        </id_range>
      </domains>
      <allow_unauthenticated_participants>false</allow_unauthenticated_participants>
      <enable_join_access_control>true</enable_join_access_control>
      <discovery_protection_kind>ENCRYPT</discovery_protection_kind>
      <liveliness_protection_kind>ENCRYPT</liveliness_protection_kind>
      <rtps_protection_kind>NONE</rtps_protection_kind>
      <topic_access_rules>
        <topic_rule>
          <topic_expression>*</topic_expression>
          <enable_discovery_protection>true</enable_discovery_protection>
          <enable_liveliness_protection>true</enable_liveliness_protection>
          <enable_read_access_control>true</enable_read_access_control>
          <enable_write_access_control>true</enable_write_access_control>
          <metadata_protection_kind>ENCRYPT</metadata_protection_kind>
          <data_protection_kind>NONE</data_protection_kind>
        </topic_rule>
      </topic_access_rules>
    </domain_rule>
  </domain_access_rules>
</dds>
"#
    .to_string()
}

/// The permissions document of `subject` (an X.509 subject such as `CN=/edam/tracker`):
/// valid from `not_before` to `not_after` (Unix seconds), allowing exactly `policy` on every
/// domain, denying everything else.
pub fn permissions_xml(
    subject: &str,
    policy: &TopicPolicy,
    not_before: i64,
    not_after: i64,
) -> String {
    let list = |topics: &[String]| -> String {
        topics
            .iter()
            .map(|t| format!("            <topic>{}</topic>\n", xml_escape(t)))
            .collect()
    };
    let mut rule = String::new();
    if !policy.publish.is_empty() {
        rule.push_str(&format!(
            "        <publish>\n          <topics>\n{}          </topics>\n        </publish>\n",
            list(&policy.publish)
        ));
    }
    if !policy.subscribe.is_empty() {
        rule.push_str(&format!(
            "        <subscribe>\n          <topics>\n{}          </topics>\n        </subscribe>\n",
            list(&policy.subscribe)
        ));
    }
    format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-SECURITY/20170901/omg_shared_ca_permissions.xsd">
  <permissions>
    <grant name="{name}">
      <subject_name>{subject}</subject_name>
      <validity>
        <not_before>{nb}</not_before>
        <not_after>{na}</not_after>
      </validity>
      <allow_rule>
        <domains>
          <id_range>
            <min>0</min>
            <max>232</max>
          </id_range>
        </domains>
{rule}      </allow_rule>
      <default>DENY</default>
    </grant>
  </permissions>
</dds>
"#,
        name = xml_escape(subject),
        subject = xml_escape(subject),
        nb = iso_utc(not_before),
        na = iso_utc(not_after),
    )
}

/// `YYYY-MM-DDThh:mm:ss` (UTC) of Unix seconds `t`, the XSD dateTime the permissions use.
pub fn iso_utc(t: i64) -> String {
    let days = t.div_euclid(86_400);
    let secs = t.rem_euclid(86_400);
    // Civil date from days since 1970-01-01 (the proleptic Gregorian calendar).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}",
        secs / 3600,
        (secs / 60) % 60,
        secs % 60
    )
}

/// Unix seconds of a `YYYY-MM-DDThh:mm:ss` (UTC; a trailing `Z` is accepted) dateTime.
pub fn parse_iso_utc(s: &str) -> Option<i64> {
    let s = s.trim().trim_end_matches('Z');
    let (date, time) = s.split_once('T')?;
    let mut d = date.split('-').map(|x| x.parse::<i64>().ok());
    let (y, m, day) = (d.next()??, d.next()??, d.next()??);
    let mut t = time.split(':').map(|x| x.parse::<i64>().ok());
    let (hh, mm, ss) = (t.next()??, t.next()??, t.next()??);
    if !(1..=12).contains(&m) || !(1..=31).contains(&day) || hh > 23 || mm > 59 || ss > 60 {
        return None;
    }
    // Days from civil (inverse of iso_utc).
    let y2 = if m <= 2 { y - 1 } else { y };
    let era = y2.div_euclid(400);
    let yoe = y2.rem_euclid(400);
    let mp = if m > 2 { m - 3 } else { m + 9 };
    let doy = (153 * mp + 2) / 5 + day - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    let days = era * 146_097 + doe - 719_468;
    Some(days * 86_400 + hh * 3600 + mm * 60 + ss)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::test_vars as vars;

    #[test]
    fn variables_are_read_as_rcl_reads_them_and_odd_spellings_refused() {
        let s = SecuritySettings::from_vars(vars(&[])).unwrap();
        assert_eq!(s, SecuritySettings::default());
        let s = SecuritySettings::from_vars(vars(&[
            (ENABLE_VAR, "true"),
            (STRATEGY_VAR, "Enforce"),
            (KEYSTORE_VAR, "/ks"),
        ]))
        .unwrap();
        assert!(s.enabled && s.enforce);
        assert_eq!(s.enclave_for("tracker"), "/edam/tracker");
        let s = SecuritySettings::from_vars(vars(&[(ENCLAVE_OVERRIDE_VAR, "/viewer")])).unwrap();
        assert_eq!(s.enclave_for("tracker"), "/viewer");
        for (k, v) in [
            (ENABLE_VAR, "TRUE"),
            (ENABLE_VAR, "1"),
            (STRATEGY_VAR, "enforce"),
            (ENCLAVE_OVERRIDE_VAR, "/edam/../x"),
            (ENCLAVE_OVERRIDE_VAR, "edam"),
        ] {
            let err = SecuritySettings::from_vars(vars(&[(k, v)]))
                .unwrap_err()
                .to_string();
            assert!(err.contains(v), "{err}");
        }
        let back = SecuritySettings::from_vars(vars(
            &SecuritySettings::enforced(Path::new("/ks"))
                .to_env()
                .iter()
                .map(|(k, v)| (*k, v.as_str()))
                .collect::<Vec<_>>(),
        ))
        .unwrap();
        assert_eq!(back, SecuritySettings::enforced(Path::new("/ks")));
    }

    #[test]
    fn enforce_refuses_and_permissive_runs_plain_without_credentials() {
        let dir = tempfile::tempdir().unwrap();
        let mut s = SecuritySettings::enforced(dir.path());
        let err = resolve(&s, "tracker").unwrap_err().to_string();
        if cfg!(feature = "security") {
            assert!(
                err.contains("enclaves/edam/tracker") && err.contains("enclave create"),
                "{err}"
            );
        } else {
            assert!(err.contains("--features security"), "{err}");
        }
        s.enforce = false;
        assert_eq!(resolve(&s, "tracker").unwrap(), ParticipantSecurity::Plain);
        s.enabled = false;
        s.enforce = true;
        assert_eq!(resolve(&s, "tracker").unwrap(), ParticipantSecurity::Plain);
    }

    #[test]
    fn node_policies_name_the_dds_topics_each_node_uses() {
        let t = TopicPolicy::for_node("tracker").unwrap();
        assert!(t.subscribe.contains(&"rt/endoscope/image_raw".to_string()));
        assert!(t.publish.contains(&"rt/edam/pose".to_string()));
        assert!(
            t.publish
                .contains(&"rr/edam/reset_trackerReply".to_string())
        );
        assert!(
            t.subscribe
                .contains(&"rq/edam/tracker/get_parametersRequest".to_string())
        );
        assert!(!t.publish.contains(&"rt/endoscope/image_raw".to_string()));
        let f = TopicPolicy::for_node("fusion").unwrap();
        assert!(!f.subscribe.contains(&"rt/endoscope/image_raw".to_string()));
        let r = TopicPolicy::for_node("replay").unwrap();
        assert!(!r.publish.contains(&"rt/edam/pose".to_string()));
        assert!(TopicPolicy::for_node("viewer").is_none());
        assert!(
            r.subscribe
                .contains(&"rq/edam/replay/list_parametersRequest".to_string())
        );
        let v = TopicPolicy::custom(&["viewer".into()], &[], &["/edam/pose".into()]);
        assert!(v.subscribe.contains(&"rt/edam/pose".to_string()));
        assert!(
            v.publish
                .contains(&"rr/edam/viewer/get_parametersReply".to_string())
        );
        assert!(!v.subscribe.iter().any(|t| t.contains("image")));
        for n in EDAM_NODES {
            assert!(TopicPolicy::for_node(n).is_some(), "{n}");
        }
        let xml = permissions_xml("CN=/edam/tracker", &t, 0, 86_400);
        assert!(xml.contains("<topic>rt/edam/pose</topic>"));
        assert!(xml.contains("<not_after>1970-01-02T00:00:00</not_after>"));
        assert!(xml.contains("<default>DENY</default>"));
    }

    #[test]
    fn dates_round_trip() {
        for t in [0, 86_399, 951_782_400, 1_797_465_600, 4_102_444_799] {
            assert_eq!(parse_iso_utc(&iso_utc(t)), Some(t), "{}", iso_utc(t));
        }
        assert_eq!(iso_utc(951_782_400), "2000-02-29T00:00:00");
        assert_eq!(parse_iso_utc("2030-01-01T00:00:00Z"), Some(1_893_456_000));
        assert_eq!(parse_iso_utc("2030-13-01T00:00:00"), None);
    }
}
