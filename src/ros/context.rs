//! DDS participant creation honouring the ROS 2 networking variables.
//!
//! `ros2_client::Context::new()` always joins domain 0 and every network interface; it ignores
//! `ROS_DOMAIN_ID`, `ROS_LOCALHOST_ONLY` and `ROS_AUTOMATIC_DISCOVERY_RANGE`. We read them
//! here and build the RustDDS participant ourselves.
//!
//! User data goes by unicast only: the participant announces no multicast user-data locator
//! (discovery still uses multicast). Upstream RustDDS announces 239.255.0.1:7401 on every
//! reader, which ROS 2 on Fast DDS does not do and which made a Fast DDS reliable writer abort
//! (issue 15), and which would put endoscope images on every host of a real network that
//! joined the group. `EDAM_DDS_MULTICAST_USER_DATA=1` brings the multicast locator back.

use std::net::Ipv4Addr;

use ros2_client::Context;
use rustdds::DomainParticipantBuilder;

use super::RosError;

/// Where DDS may talk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NetworkSettings {
    /// DDS domain (`ROS_DOMAIN_ID`, 0..=232).
    pub domain_id: u16,
    /// Restrict discovery and traffic to 127.0.0.1.
    pub localhost_only: bool,
    /// Also announce (and listen on) the shared multicast user-data locator
    /// (239.255.0.1, port 7401 + 250 * domain), as upstream RustDDS does; off by default, so
    /// remote writers send user data by unicast (`EDAM_DDS_MULTICAST_USER_DATA=1`).
    pub multicast_user_data: bool,
}

/// The variable that sets [`NetworkSettings::multicast_user_data`] (`1` or `0`).
pub const MULTICAST_USER_DATA_VAR: &str = "EDAM_DDS_MULTICAST_USER_DATA";

impl NetworkSettings {
    /// Loopback only on `domain_id`: what the demo and the tests use, so that they never
    /// announce themselves on a hospital network.
    pub fn loopback(domain_id: u16) -> Self {
        Self {
            domain_id,
            localhost_only: true,
            multicast_user_data: false,
        }
    }

    /// From the ROS 2 environment: `ROS_DOMAIN_ID` (default 0), `ROS_LOCALHOST_ONLY=1`
    /// (Humble) or `ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST` (Jazzy; `OFF` is treated as
    /// localhost too, since we have no static peers to fall back on), and
    /// `EDAM_DDS_MULTICAST_USER_DATA=1` ([`MULTICAST_USER_DATA_VAR`], default 0).
    pub fn from_env() -> Result<Self, RosError> {
        Self::from_vars(|name| std::env::var(name).ok())
    }

    /// As [`NetworkSettings::from_env`] with a custom variable lookup (for tests).
    pub fn from_vars(get: impl Fn(&str) -> Option<String>) -> Result<Self, RosError> {
        let domain_id = match get("ROS_DOMAIN_ID").filter(|v| !v.trim().is_empty()) {
            None => 0,
            Some(v) => match v.trim().parse::<u16>() {
                Ok(d) if d <= 232 => d,
                _ => {
                    return Err(RosError::Env {
                        name: "ROS_DOMAIN_ID",
                        value: v,
                        expected: "an integer from 0 to 232",
                    });
                }
            },
        };
        let mut localhost_only = false;
        if let Some(v) = get("ROS_LOCALHOST_ONLY").filter(|v| !v.trim().is_empty()) {
            match v.trim() {
                "1" => localhost_only = true,
                "0" => {}
                _ => {
                    return Err(RosError::Env {
                        name: "ROS_LOCALHOST_ONLY",
                        value: v,
                        expected: "0 or 1",
                    });
                }
            }
        }
        if let Some(v) = get("ROS_AUTOMATIC_DISCOVERY_RANGE").filter(|v| !v.trim().is_empty()) {
            match v.trim().to_ascii_uppercase().as_str() {
                "LOCALHOST" | "OFF" => localhost_only = true,
                "SUBNET" | "SYSTEM_DEFAULT" => {}
                _ => {
                    return Err(RosError::Env {
                        name: "ROS_AUTOMATIC_DISCOVERY_RANGE",
                        value: v,
                        expected: "LOCALHOST, SUBNET, OFF or SYSTEM_DEFAULT",
                    });
                }
            }
        }
        let multicast_user_data =
            match get(MULTICAST_USER_DATA_VAR).filter(|v| !v.trim().is_empty()) {
                None => false,
                Some(v) => match v.trim() {
                    "1" => true,
                    "0" => false,
                    _ => {
                        return Err(RosError::Env {
                            name: MULTICAST_USER_DATA_VAR,
                            value: v,
                            expected: "0 or 1",
                        });
                    }
                },
            };
        Ok(Self {
            domain_id,
            localhost_only,
            multicast_user_data,
        })
    }

    /// The environment variables that make a child process use these settings.
    pub fn to_env(&self) -> Vec<(&'static str, String)> {
        let mut out = vec![("ROS_DOMAIN_ID", self.domain_id.to_string())];
        if self.localhost_only {
            out.push(("ROS_LOCALHOST_ONLY", "1".into()));
            out.push(("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST".into()));
        }
        if self.multicast_user_data {
            out.push((MULTICAST_USER_DATA_VAR, "1".into()));
        }
        out
    }
}

/// A ROS 2 context on a participant built with `settings`, for node `node_name`: secured with
/// its enclave when the `ROS_SECURITY_*` variables ask for it ([`super::security::resolve`]).
pub fn create_context(settings: &NetworkSettings, node_name: &str) -> Result<Context, RosError> {
    let security =
        super::security::resolve(&super::security::SecuritySettings::from_env()?, node_name)?;
    let participant = match build_participant(settings, &security) {
        Ok(p) => p,
        Err(e) => match &security {
            super::security::ParticipantSecurity::Secure {
                enclave,
                dir,
                enforce,
            } => {
                let err = super::security::SecurityError::Refused {
                    enclave: enclave.clone(),
                    dir: dir.clone(),
                    reason: e,
                };
                if *enforce {
                    return Err(err.into());
                }
                tracing::warn!("DDS Security NOT active for node {node_name} (Permissive): {err}");
                build_participant(settings, &super::security::ParticipantSecurity::Plain)
                    .map_err(|e| RosError::create("DDS participant", e))?
            }
            super::security::ParticipantSecurity::Plain => {
                return Err(RosError::create("DDS participant", e));
            }
        },
    };
    if let super::security::ParticipantSecurity::Secure { enclave, dir, .. } = &security {
        tracing::info!(
            "DDS Security on: node {node_name} joins as enclave {enclave} ({})",
            dir.display()
        );
    }
    Context::from_domain_participant(participant).map_err(|e| RosError::create("ROS 2 context", e))
}

fn build_participant(
    settings: &NetworkSettings,
    security: &super::security::ParticipantSecurity,
) -> Result<rustdds::DomainParticipant, String> {
    // The user_traffic_multicast option is edam's patch of RustDDS (vendor/rustdds/EDAM-PATCH.md).
    let mut builder = DomainParticipantBuilder::new(settings.domain_id)
        .user_traffic_multicast(settings.multicast_user_data);
    if settings.localhost_only {
        builder = builder.with_only_networks([Ipv4Addr::LOCALHOST]);
    }
    match security {
        super::security::ParticipantSecurity::Plain => {}
        #[cfg(feature = "security")]
        super::security::ParticipantSecurity::Secure { dir, .. } => {
            // The file names rmw_dds_common uses; keys are unencrypted (no password).
            builder = builder.builtin_security(
                rustdds::DomainParticipantSecurityConfigFiles::with_ros_default_names(
                    dir,
                    String::new(),
                ),
            );
        }
        // resolve() never gives Secure without the feature.
        #[cfg(not(feature = "security"))]
        super::security::ParticipantSecurity::Secure { .. } => {
            return Err(super::security::SecurityError::NotBuilt.to_string());
        }
    }
    builder.build().map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros::test_vars as vars;

    #[test]
    fn environment_is_honoured() {
        let s = NetworkSettings::from_vars(vars(&[])).unwrap();
        assert_eq!(
            s,
            NetworkSettings {
                domain_id: 0,
                localhost_only: false,
                multicast_user_data: false,
            }
        );
        let s = NetworkSettings::from_vars(vars(&[
            ("ROS_DOMAIN_ID", "42"),
            ("ROS_LOCALHOST_ONLY", "1"),
        ]))
        .unwrap();
        assert_eq!(
            s,
            NetworkSettings {
                domain_id: 42,
                localhost_only: true,
                multicast_user_data: false,
            }
        );
        let s = NetworkSettings::from_vars(vars(&[("ROS_AUTOMATIC_DISCOVERY_RANGE", "localhost")]))
            .unwrap();
        assert!(s.localhost_only);
        let back = NetworkSettings::from_vars(vars(&[
            ("ROS_DOMAIN_ID", "7"),
            ("ROS_LOCALHOST_ONLY", "1"),
        ]))
        .unwrap();
        let env = back.to_env();
        assert!(env.contains(&("ROS_DOMAIN_ID", "7".to_string())));
        assert!(!env.iter().any(|(k, _)| *k == MULTICAST_USER_DATA_VAR));
        let s = NetworkSettings::from_vars(vars(&[(MULTICAST_USER_DATA_VAR, "1")])).unwrap();
        assert!(s.multicast_user_data);
        assert!(
            s.to_env()
                .contains(&(MULTICAST_USER_DATA_VAR, "1".to_string()))
        );
    }

    #[test]
    fn bad_values_are_refused_with_the_variable_name() {
        for (k, v) in [
            ("ROS_DOMAIN_ID", "300"),
            ("ROS_DOMAIN_ID", "x"),
            ("ROS_LOCALHOST_ONLY", "yes"),
            ("ROS_AUTOMATIC_DISCOVERY_RANGE", "WAN"),
            (MULTICAST_USER_DATA_VAR, "yes"),
        ] {
            let err = NetworkSettings::from_vars(vars(&[(k, v)]))
                .unwrap_err()
                .to_string();
            assert!(err.contains(k), "{err}");
        }
    }
}
