//! `edam security`: keystores and enclaves in the layout of `ros2 security`, and a check of an
//! enclave's credentials (README "Security").

use std::path::PathBuf;

/// `edam security ...`.
#[derive(Debug, clap::Subcommand)]
pub enum SecurityCommand {
    /// Keystores: the identity and permissions CAs and the signed governance.
    #[command(subcommand)]
    Keystore(KeystoreCommand),
    /// Enclaves: one participant's certificate, key and signed permissions.
    #[command(subcommand)]
    Enclave(EnclaveCommand),
}

/// `edam security keystore ...`.
#[derive(Debug, clap::Subcommand)]
pub enum KeystoreCommand {
    /// Create a keystore (as `ros2 security create_keystore`): public/, private/ (keep it
    /// off the robot's machines), enclaves/governance.xml and .p7s.
    Create {
        /// The new keystore folder (must not hold a keystore yet).
        dir: PathBuf,
        /// Validity of the two CAs, in days.
        #[arg(long, default_value_t = 3650)]
        days: u32,
        /// Also create the enclave of every edam participant (/edam/depth, /edam/tracker,
        /// /edam/fusion, /edam/replay, /edam/record, /edam/probe, /edam/stalled_viewer,
        /// /edam/param_client), valid for --enclave-days.
        #[arg(long)]
        edam_enclaves: bool,
        /// Validity of those enclaves, in days.
        #[arg(long, default_value_t = 365)]
        enclave_days: u32,
    },
}

/// `edam security enclave ...`.
#[derive(Debug, clap::Subcommand)]
pub enum EnclaveCommand {
    /// Create (or renew) an enclave (as `ros2 security create_enclave`). An edam participant
    /// (`/edam/tracker`, ...) gets permissions for exactly the topics and services it uses;
    /// any other enclave only what --publish / --subscribe name (plus the ROS graph topics).
    Create {
        /// The keystore.
        keystore: PathBuf,
        /// The enclave, an absolute ROS name (`/edam/tracker`).
        enclave: String,
        /// Validity of the certificate and the permissions, in days.
        #[arg(long, default_value_t = 365)]
        days: u32,
        /// A ROS topic it may also publish (`/edam/pose`); repeatable.
        #[arg(long)]
        publish: Vec<String>,
        /// A ROS topic it may also subscribe to; repeatable.
        #[arg(long)]
        subscribe: Vec<String>,
        /// A node that will run with this enclave (name only, in namespace /edam): it may
        /// serve its own parameter services, as every ros2-client node does; repeatable.
        /// Default for an enclave that is not an edam participant: its last name token.
        #[arg(long)]
        node: Vec<String>,
    },
    /// Check an enclave's credentials now, as a node does before it joins.
    Check {
        /// The keystore.
        keystore: PathBuf,
        /// The enclave (`/edam/tracker`).
        enclave: String,
    },
}

/// `edam security`.
#[cfg(not(feature = "security"))]
pub fn run(_cmd: SecurityCommand) -> anyhow::Result<()> {
    Err(edam::ros::security::SecurityError::NotBuilt.into())
}

/// `edam security`.
#[cfg(feature = "security")]
pub fn run(cmd: SecurityCommand) -> anyhow::Result<()> {
    use edam::ros::security::keystore::{self, Validity};
    use edam::ros::security::{self as sec, TopicPolicy};

    let policy_of = |enclave: &str, nodes: &[String], publish: &[String], subscribe: &[String]| {
        let node = enclave.strip_prefix("/edam/").unwrap_or("");
        let mut nodes = nodes.to_vec();
        if nodes.is_empty() {
            nodes.push(enclave.rsplit('/').next().unwrap_or("").to_string());
        }
        let mut p = match TopicPolicy::for_node(node) {
            Some(p) => p,
            None if publish.is_empty() && subscribe.is_empty() => anyhow::bail!(
                "enclave {enclave} is not an edam participant ({}): name the ROS topics it may \
                 use with --publish / --subscribe",
                sec::EDAM_NODES.map(|n| format!("/edam/{n}")).join(", ")
            ),
            None => TopicPolicy::custom(&nodes, &[], &[]),
        };
        let extra = TopicPolicy::custom(&nodes, publish, subscribe);
        p.publish.extend(extra.publish);
        p.subscribe.extend(extra.subscribe);
        p.publish.sort();
        p.publish.dedup();
        p.subscribe.sort();
        p.subscribe.dedup();
        Ok(p)
    };
    match cmd {
        SecurityCommand::Keystore(KeystoreCommand::Create {
            dir,
            days,
            edam_enclaves,
            enclave_days,
        }) => {
            keystore::create_keystore(&dir, days)?;
            println!("keystore {} created (CAs valid {days} days)", dir.display());
            if edam_enclaves {
                for node in sec::EDAM_NODES {
                    let enclave = format!("/edam/{node}");
                    let p = policy_of(&enclave, &[], &[], &[])?;
                    let d = keystore::create_enclave(
                        &dir,
                        &enclave,
                        &p,
                        Validity::days_from_now(enclave_days),
                    )?;
                    println!("enclave {enclave}: {}", d.display());
                }
            }
            println!(
                "keep {} on the administrator's machine; a node needs only its enclave folder",
                dir.join("private").display()
            );
        }
        SecurityCommand::Enclave(EnclaveCommand::Create {
            keystore: ks,
            enclave,
            days,
            publish,
            subscribe,
            node,
        }) => {
            sec::enclave_dir_name(&enclave)?;
            let p = policy_of(&enclave, &node, &publish, &subscribe)?;
            let d = keystore::create_enclave(&ks, &enclave, &p, Validity::days_from_now(days))?;
            println!(
                "enclave {enclave}: {} (valid {days} days; publishes {} topics, subscribes {})",
                d.display(),
                p.publish.len(),
                p.subscribe.len()
            );
        }
        SecurityCommand::Enclave(EnclaveCommand::Check {
            keystore: ks,
            enclave,
        }) => {
            let d = sec::enclave_dir(&ks, &enclave)?;
            sec::check_enclave(&enclave, &d, sec::unix_now())?;
            println!("enclave {enclave}: {}: credentials valid", d.display());
        }
    }
    Ok(())
}
