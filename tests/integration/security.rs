//! DDS Security (README "Security"): keystores in `ros2 security`'s layout, nodes that honour
//! `ROS_SECURITY_*`, and what outsiders get: real processes over real DDS, each test in its
//! own loopback-only network namespace (see `kit::netns`).
//!
//! These need the `security` feature (`tools/run test` builds it); without it the one test
//! below fails under CI instead of skipping unseen.

#![allow(clippy::unwrap_used, clippy::expect_used)]

#[cfg(not(feature = "security"))]
#[test]
fn security_tests_need_the_security_feature() {
    assert!(
        std::env::var_os("CI").is_none(),
        "CI must run the DDS Security tests: build them with `cargo test --features security` \
         (tools/run test does)"
    );
    eprintln!("SKIPPED: the DDS Security tests need `cargo test --features security`");
}

#[cfg(feature = "security")]
mod secure {
    use std::net::Ipv4Addr;
    use std::path::{Path, PathBuf};
    use std::process::Command;
    use std::sync::Arc;
    use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
    use std::time::Duration;

    use edam::ros::security::keystore::{self, Validity};
    use edam::ros::security::{self as sec, SecuritySettings, TopicPolicy};
    use rustdds::policy::{History, Reliability};
    use rustdds::{DomainParticipant, QosPolicyBuilder, TopicKind};

    use crate::kit::{self, Proc, edam, netns, run, text, wait_exit};

    const FRAMES: usize = 60;

    /// A keystore with every edam enclave, made by the CLI as a user would.
    fn keystore(dir: &Path) -> PathBuf {
        let ks = dir.join("keystore");
        let out = run(edam()
            .args(["security", "keystore", "create"])
            .arg(&ks)
            .arg("--edam-enclaves"));
        assert!(out.status.success(), "{}", text(&out));
        ks
    }

    /// `cmd` with the variables of an enforced secure run on `ks` (and `enclave` for all its
    /// nodes, when given).
    fn secured(cmd: &mut Command, ks: &Path, enclave: Option<&str>) {
        let mut s = SecuritySettings::enforced(ks);
        s.enclave_override = enclave.map(str::to_string);
        cmd.envs(s.to_env());
    }

    fn write_params(dir: &Path) -> PathBuf {
        let p = dir.join("params.yaml");
        let d = dir.display();
        std::fs::write(
            &p,
            format!(
                "depth:\n  ros__parameters:\n    source: topic\n\
                 tracker:\n  ros__parameters:\n    trajectory_out: {d}/traj.txt\n\
                 fusion:\n  ros__parameters:\n    mesh_out: {d}/mesh.ply\n"
            ),
        )
        .unwrap();
        p
    }

    /// `edam launch`, secured with `ks` (plain without), once its tracker has started.
    fn launch_tagged(dir: &Path, ks: Option<&Path>, tag: &str) -> Proc {
        let params = write_params(dir);
        let mut cmd = edam();
        cmd.args(["launch", "--localhost", "--params"]).arg(&params);
        if let Some(ks) = ks {
            secured(&mut cmd, ks, None);
        }
        let p = Proc::spawn("edam launch", cmd, &dir.join(format!("launch{tag}.log")));
        assert!(
            p.wait_for_log("tracker started", 90.0),
            "the tracker did not start\n{}",
            p.log_text()
        );
        p
    }

    fn launch(dir: &Path, ks: &Path) -> Proc {
        launch_tagged(dir, Some(ks), "")
    }

    fn replay(dir: &Path, seq: &Path, ks: &Path, tag: &str) -> Proc {
        replay_tagged(dir, seq, Some(ks), tag)
    }

    /// `edam replay` of `seq` at 10 Hz, secured with `ks` (plain without).
    fn replay_tagged(dir: &Path, seq: &Path, ks: Option<&Path>, tag: &str) -> Proc {
        let mut cmd = edam();
        cmd.arg("replay").arg(seq).args([
            "--with-depth",
            "--localhost",
            "--wait-for-subscribers",
            "2",
            "--json",
            // 10 Hz: the test asserts on delivery, not on speed; the tracker skips images when
            // the two shared cores are busy (it counts them).
            "--fps",
            "10",
        ]);
        if let Some(ks) = ks {
            secured(&mut cmd, ks, None);
        }
        Proc::spawn("replay", cmd, &dir.join(format!("replay{tag}.log")))
    }

    /// The secured pipeline (`launch`) and the camera (`replay`) over `seq` once, to the end;
    /// then the nodes are stopped and the counting threads `counters` told to stop (`stop`)
    /// and joined. Returns the stopped nodes (for their logs).
    fn play_secured(
        dir: &Path,
        seq: &Path,
        ks: &Path,
        counters: [std::thread::JoinHandle<()>; 2],
        stop: &AtomicBool,
    ) -> Proc {
        let mut nodes = launch(dir, ks);
        let mut camera = replay(dir, seq, ks, "");
        assert_eq!(wait_exit(&mut camera, 180.0), 0, "{}", camera.log_text());
        std::thread::sleep(Duration::from_secs(2));
        assert_eq!(nodes.stop(30.0), Some(0), "{}", nodes.log_text());
        stop.store(true, Ordering::SeqCst);
        for h in counters {
            h.join().unwrap();
        }
        nodes
    }

    /// The start of a secured-pipeline test: `None` outside its network namespace (the test
    /// then ran inside one, see `kit::netns`); inside, a temporary folder, a keystore with
    /// every edam enclave and a synthetic sequence in it.
    fn secured_test(test: &str) -> Option<(tempfile::TempDir, PathBuf, PathBuf)> {
        if !netns::enter(module_path!(), test) {
            return None;
        }
        let dir = tempfile::tempdir().unwrap();
        let ks = keystore(dir.path());
        let seq = kit::synth_sequence(dir.path(), FRAMES);
        Some((dir, ks, seq))
    }

    /// `key=N` from the last `<node>: stopped (...)` line of a log.
    fn counter(log: &str, node: &str, key: &str) -> Option<u64> {
        let line = log
            .lines()
            .rev()
            .find(|l| l.contains(&format!("{node}: stopped (")))?;
        line.split(['(', ',', ')'])
            .map(str::trim)
            .find_map(|kv| kv.strip_prefix(&format!("{key}=")))
            .and_then(|v| v.parse().ok())
    }

    fn plain_participant() -> DomainParticipant {
        rustdds::DomainParticipantBuilder::new(0)
            .with_only_networks([Ipv4Addr::LOCALHOST])
            .build()
            .unwrap()
    }

    fn secure_participant(enclave_dir: &Path) -> DomainParticipant {
        rustdds::DomainParticipantBuilder::new(0)
            .with_only_networks([Ipv4Addr::LOCALHOST])
            .builtin_security(
                rustdds::DomainParticipantSecurityConfigFiles::with_ros_default_names(
                    enclave_dir,
                    String::new(),
                ),
            )
            .build()
            .unwrap()
    }

    fn best_effort() -> rustdds::QosPolicies {
        QosPolicyBuilder::new()
            .reliability(Reliability::BestEffort)
            .history(History::KeepLast { depth: 100 })
            .build()
    }

    /// A thread that counts the samples of type `M` on DDS topic `topic` until `stop`.
    fn count_samples<M: serde::de::DeserializeOwned + Send + 'static>(
        dp: &DomainParticipant,
        topic: &str,
        dds_type: &str,
        stop: Arc<AtomicBool>,
    ) -> (Arc<AtomicU64>, std::thread::JoinHandle<()>) {
        let t = dp
            .create_topic(
                topic.into(),
                dds_type.into(),
                &best_effort(),
                TopicKind::NoKey,
            )
            .unwrap();
        let sub = dp.create_subscriber(&best_effort()).unwrap();
        let mut reader = sub
            .create_datareader_no_key_cdr::<M>(&t, Some(best_effort()))
            .unwrap_or_else(|e| panic!("reader on {topic}: {e}"));
        let n = Arc::new(AtomicU64::new(0));
        let count = n.clone();
        // Samples of this participant's own writers (the intruder's) do not count.
        let own = rustdds::RTPSEntity::guid(dp).prefix;
        let h = std::thread::spawn(move || {
            while !stop.load(Ordering::SeqCst) {
                while let Ok(Some(s)) = reader.take_next_sample() {
                    if s.sample_info().writer_guid().prefix != own {
                        count.fetch_add(1, Ordering::SeqCst);
                    }
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        (n, h)
    }

    #[test]
    fn keystore_has_the_ros2_security_layout_and_openssl_verifies_it() {
        let dir = tempfile::tempdir().unwrap();
        let ks = keystore(dir.path());
        for f in [
            "public/identity_ca.cert.pem",
            "public/permissions_ca.cert.pem",
            "private/identity_ca.key.pem",
            "private/permissions_ca.key.pem",
            "enclaves/governance.xml",
            "enclaves/governance.p7s",
        ] {
            assert!(ks.join(f).is_file(), "{f} missing");
        }
        let tracker = ks.join("enclaves/edam/tracker");
        for f in [
            "cert.pem",
            "key.pem",
            "governance.p7s",
            "permissions.xml",
            "permissions.p7s",
            "identity_ca.cert.pem",
            "permissions_ca.cert.pem",
        ] {
            assert!(
                tracker.join(f).is_file(),
                "enclaves/edam/tracker/{f} missing"
            );
        }
        use std::os::unix::fs::PermissionsExt as _;
        for key in [
            ks.join("private/identity_ca.key.pem"),
            tracker.join("key.pem"),
        ] {
            let mode = std::fs::metadata(&key).unwrap().permissions().mode() & 0o777;
            assert_eq!(mode, 0o600, "{}", key.display());
        }
        // The permissions name exactly the tracker's topics, and deny the rest.
        let perms = std::fs::read_to_string(tracker.join("permissions.xml")).unwrap();
        assert!(perms.contains("<subject_name>CN=/edam/tracker</subject_name>"));
        assert!(perms.contains("<topic>rt/edam/pose</topic>"));
        assert!(perms.contains("<topic>rt/endoscope/image_raw</topic>"));
        assert!(
            !perms.contains("<topic>rt/edam/map_chunk</topic>"),
            "{perms}"
        );
        assert!(perms.contains("<default>DENY</default>"));
        let gov = std::fs::read_to_string(ks.join("enclaves/governance.xml")).unwrap();
        assert!(gov.contains("<metadata_protection_kind>ENCRYPT</metadata_protection_kind>"));
        assert!(gov.contains("<data_protection_kind>NONE</data_protection_kind>"));
        assert!(gov.contains("<allow_unauthenticated_participants>false"));

        // An independent check: the openssl command line accepts what we wrote.
        if Command::new("openssl").arg("version").output().is_err() {
            assert!(
                std::env::var_os("CI").is_none(),
                "CI must have the openssl command"
            );
            eprintln!("SKIPPED (openssl part): no openssl command");
        } else {
            let ok = |args: &[&str]| {
                let out = Command::new("openssl").args(args).output().unwrap();
                assert!(out.status.success(), "openssl {args:?}: {}", text(&out));
            };
            let p = |f: &str| tracker.join(f).display().to_string();
            ok(&[
                "verify",
                "-CAfile",
                &p("identity_ca.cert.pem"),
                &p("cert.pem"),
            ]);
            for doc in ["governance.p7s", "permissions.p7s"] {
                ok(&[
                    "smime",
                    "-verify",
                    "-in",
                    &p(doc),
                    "-CAfile",
                    &p("permissions_ca.cert.pem"),
                    "-out",
                    "/dev/null",
                ]);
            }
        }
        let out = run(edam()
            .args(["security", "enclave", "check"])
            .arg(&ks)
            .arg("/edam/tracker"));
        assert!(out.status.success(), "{}", text(&out));
        // Not an edam participant and no topics named: refused.
        let out = run(edam()
            .args(["security", "enclave", "create"])
            .arg(&ks)
            .arg("/viewer"));
        assert!(!out.status.success());
        assert!(text(&out).contains("--subscribe"), "{}", text(&out));
    }

    /// Starts `edam node tracker` with `env` and returns (exit code, log) once it exits, or
    /// fails if it is still running after 30 s.
    fn tracker_refuses(dir: &Path, tag: &str, env: Vec<(&'static str, String)>) -> String {
        let params = write_params(dir);
        let mut cmd = edam();
        cmd.args(["node", "tracker", "--localhost", "--params"])
            .arg(&params)
            .envs(env);
        let mut p = Proc::spawn("tracker", cmd, &dir.join(format!("tracker-{tag}.log")));
        let rc = wait_exit(&mut p, 30.0);
        let log = p.log_text();
        assert_ne!(rc, 0, "{tag}: the tracker started\n{log}");
        assert!(!log.contains("tracker started"), "{tag}\n{log}");
        eprintln!("{tag}: {}", log.lines().last().unwrap_or(""));
        log
    }

    #[test]
    fn bad_credentials_are_refused_with_a_clear_error() {
        if !netns::enter(
            module_path!(),
            "bad_credentials_are_refused_with_a_clear_error",
        ) {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let ks = keystore(dir.path());
        let enforced = SecuritySettings::enforced(&ks);
        let tracker_dir = ks.join("enclaves/edam/tracker");
        let policy = TopicPolicy::for_node("tracker").unwrap();
        let renew = || {
            keystore::create_enclave(&ks, "/edam/tracker", &policy, Validity::days_from_now(30))
                .unwrap();
        };

        // No such enclave.
        let mut s = enforced.clone();
        s.enclave_override = Some("/edam/nobody".into());
        let log = tracker_refuses(dir.path(), "missing", s.to_env());
        assert!(
            log.contains("enclaves/edam/nobody") && log.contains("no such enclave folder"),
            "{log}"
        );

        // A tampered certificate: one character of its body changed.
        let cert = tracker_dir.join("cert.pem");
        let pem = std::fs::read_to_string(&cert).unwrap();
        let at = pem.len() / 2;
        let c = pem.as_bytes()[at];
        let swapped = if c == b'A' { 'B' } else { 'A' };
        let tampered = format!("{}{swapped}{}", &pem[..at], &pem[at + 1..]);
        std::fs::write(&cert, tampered).unwrap();
        let log = tracker_refuses(dir.path(), "tampered", enforced.to_env());
        assert!(
            log.contains("cert.pem") && log.contains("tampered"),
            "{log}"
        );
        renew();

        // An expired certificate (and permissions), properly signed.
        let now = sec::unix_now();
        keystore::create_enclave(
            &ks,
            "/edam/tracker",
            &policy,
            Validity {
                not_before: now - 10 * 86_400,
                not_after: now - 86_400,
            },
        )
        .unwrap();
        let log = tracker_refuses(dir.path(), "expired", enforced.to_env());
        assert!(log.contains("cert.pem") && log.contains("expired"), "{log}");
        renew();

        // Permissions signed by another keystore's permissions CA.
        let other = dir.path().join("other");
        keystore::create_keystore(&other, 30).unwrap();
        let xml = std::fs::read(tracker_dir.join("permissions.xml")).unwrap();
        keystore::sign_with_permissions_ca(&other, &xml, &tracker_dir.join("permissions.p7s"))
            .unwrap();
        let log = tracker_refuses(dir.path(), "other-ca", enforced.to_env());
        assert!(
            log.contains("permissions.p7s") && log.contains("not signed by the permissions CA"),
            "{log}"
        );
        renew();

        // Properly signed permissions that grant another subject: RustDDS's own check.
        let fusion_perms = std::fs::read(ks.join("enclaves/edam/fusion/permissions.xml")).unwrap();
        keystore::sign_with_permissions_ca(
            &ks,
            &fusion_perms,
            &tracker_dir.join("permissions.p7s"),
        )
        .unwrap();
        let log = tracker_refuses(dir.path(), "wrong-subject", enforced.to_env());
        assert!(
            log.contains("DDS Security refused") && log.contains("enclaves/edam/tracker"),
            "{log}"
        );
        renew();

        // Permissive: the same missing enclave is a warning, and the node runs unprotected.
        let mut s = enforced.clone();
        s.enforce = false;
        s.enclave_override = Some("/edam/nobody".into());
        let params = write_params(dir.path());
        let mut cmd = edam();
        cmd.args(["node", "tracker", "--localhost", "--params"])
            .arg(&params)
            .envs(s.to_env());
        let mut p = Proc::spawn("tracker", cmd, &dir.path().join("tracker-permissive.log"));
        assert!(p.wait_for_log("tracker started", 60.0), "{}", p.log_text());
        assert!(
            p.log_text().contains("DDS Security NOT active"),
            "{}",
            p.log_text()
        );
        assert_eq!(p.stop(20.0), Some(0), "{}", p.log_text());

        // And the renewed enclave works: the node starts secured.
        let mut cmd = edam();
        cmd.args(["node", "tracker", "--localhost", "--params"])
            .arg(&params)
            .envs(enforced.to_env());
        let mut p = Proc::spawn("tracker", cmd, &dir.path().join("tracker-ok.log"));
        assert!(p.wait_for_log("tracker started", 60.0), "{}", p.log_text());
        assert!(p.log_text().contains("DDS Security on"), "{}", p.log_text());
        assert_eq!(p.stop(20.0), Some(0), "{}", p.log_text());
    }

    #[test]
    fn authenticated_pipeline_delivers_poses_and_outsiders_get_nothing() {
        let Some((dir, ks, seq)) =
            secured_test("authenticated_pipeline_delivers_poses_and_outsiders_get_nothing")
        else {
            return;
        };

        // The outsider: plain RustDDS, listening to the video and the poses, and trying to
        // inject images of its own.
        let outsider = plain_participant();
        let stop = Arc::new(AtomicBool::new(false));
        let (images_seen, h1) = count_samples::<edam::msgs::Image>(
            &outsider,
            "rt/endoscope/image_raw",
            "sensor_msgs::msg::dds_::Image_",
            stop.clone(),
        );
        let (poses_seen, h2) = count_samples::<edam::msgs::PoseStamped>(
            &outsider,
            "rt/edam/pose",
            "geometry_msgs::msg::dds_::PoseStamped_",
            stop.clone(),
        );
        let fake_topic = outsider
            .create_topic(
                "rt/endoscope/image_raw".into(),
                "sensor_msgs::msg::dds_::Image_".into(),
                &best_effort(),
                TopicKind::NoKey,
            )
            .unwrap();
        let publisher = outsider.create_publisher(&best_effort()).unwrap();
        let fake_writer = publisher
            .create_datawriter_no_key_cdr::<edam::msgs::Image>(&fake_topic, Some(best_effort()))
            .unwrap();
        let injecting = stop.clone();
        let injector = std::thread::spawn(move || {
            let mut sent = 0u64;
            while !injecting.load(Ordering::SeqCst) {
                let img = edam::msgs::Image {
                    header: edam::msgs::Header {
                        stamp: edam::msgs::Time { sec: 1, nanosec: 0 },
                        frame_id: "intruder".into(),
                    },
                    height: 256,
                    width: 320,
                    encoding: "rgb8".into(),
                    is_bigendian: 0,
                    step: 960,
                    data: vec![128; 320 * 256 * 3],
                };
                if fake_writer.write(img, None).is_ok() {
                    sent += 1;
                }
                std::thread::sleep(Duration::from_millis(100));
            }
            sent
        });

        let mut nodes = launch(dir.path(), &ks);
        // A secure subscriber of our own, in another process: the poses reach it.
        let mut rec_cmd = edam();
        rec_cmd
            .args(["record", "--localhost", "--out"])
            .arg(dir.path().join("bag"))
            .arg("/edam/pose");
        secured(&mut rec_cmd, &ks, None);
        let mut recorder = Proc::spawn("record", rec_cmd, &dir.path().join("record.log"));
        // The camera starts once the recorder has the tracker's pose writer: its secure
        // handshake can take seconds on a loaded machine (13 poses went by first in one CI
        // run), and the poses published before it are not the recorder's to miss.
        assert!(
            recorder.wait_for_log("/edam/pose: a writer matched", 60.0),
            "the secure recorder never matched the tracker's pose writer\n{}\n--- launch\n{}",
            recorder.log_text(),
            nodes.log_text()
        );
        // The Cyclone DDS outsider (plain), as a camera waiting for our readers.
        let cyclone = cyclone_python().map(|py| {
            let mut c = Command::new(py);
            c.arg(kit::repo_root().join("tests/interop/cyclone_peer.py"))
                .arg(&seq)
                .args(["--match-timeout-s", "20", "--image-readers", "1"]);
            Proc::spawn("cyclone peer", c, &dir.path().join("cyclone.log"))
        });

        let mut camera = replay(dir.path(), &seq, &ks, "");
        let rc = wait_exit(&mut camera, 180.0);
        assert_eq!(rc, 0, "{}", camera.log_text());
        std::thread::sleep(Duration::from_secs(2));
        let cyclone_report = cyclone.map(|mut p| {
            let rc = wait_exit(&mut p, 60.0);
            (rc, p.log_text())
        });
        assert_eq!(recorder.stop(20.0), Some(0), "{}", recorder.log_text());
        assert_eq!(nodes.stop(30.0), Some(0), "{}", nodes.log_text());
        stop.store(true, Ordering::SeqCst);
        h1.join().unwrap();
        h2.join().unwrap();
        let injected = injector.join().unwrap();

        let launch_log = nodes.log_text();
        let rec_log = recorder.log_text();
        let context = format!("--- launch\n{launch_log}\n--- record\n{rec_log}");
        for node in ["depth", "tracker", "fusion"] {
            assert!(
                launch_log.contains(&format!("node {node} joins as enclave /edam/{node}")),
                "{node} not secured\n{context}"
            );
        }
        // Poses reached the secure recorder.
        let report: serde_json::Value = rec_log
            .lines()
            .rev()
            .find(|l| l.starts_with('{'))
            .map(|l| serde_json::from_str(l).unwrap())
            .unwrap_or_else(|| panic!("no record report\n{context}"));
        let poses = report["counts"]["/edam/pose"].as_u64().unwrap_or(0);
        eprintln!("secure recorder: {report}");
        // Every pose the tracker published once the recorder's secure handshake was done
        // reached it: the poses in the bag are the tracker's trajectory from the first one
        // recorded on, none missing. (The handshake can finish after the first poses: CI once
        // recorded 54 of 58, the 4 missing ones being, by this check's design, the first.)
        let images = counter(&launch_log, "tracker", "images").unwrap_or(0);
        let recorded_s: Vec<f64> = {
            let mut reader = edam::io::bag::BagReader::open(&dir.path().join("bag"))
                .unwrap_or_else(|e| panic!("the secure bag: {e}\n{context}"));
            let topics = ["/edam/pose".to_string()];
            reader
                .messages(Some(&topics))
                .expect("bag messages")
                .map(|m| {
                    let m = m.expect("bag message");
                    let pose: edam::msgs::PoseStamped =
                        edam::msgs::cdr::decode(&m.data, "/edam/pose").expect("a pose");
                    pose.header.stamp.sec as f64 + pose.header.stamp.nanosec as f64 * 1e-9
                })
                .collect()
        };
        let published_s: Vec<f64> = std::fs::read_to_string(dir.path().join("traj.txt"))
            .expect("the tracker's trajectory")
            .lines()
            .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
            .map(|l| l.split_whitespace().next().unwrap().parse().unwrap())
            .collect();
        let first = recorded_s.iter().copied().fold(f64::INFINITY, f64::min);
        let late_match = published_s.iter().filter(|&&t| t < first - 1e-4).count();
        let missing: Vec<f64> = published_s
            .iter()
            .copied()
            .filter(|&t| t >= first - 1e-4 && !recorded_s.iter().any(|&r| (r - t).abs() < 1e-4))
            .collect();
        assert!(
            poses >= 10
                && poses as usize == recorded_s.len()
                && missing.is_empty()
                && late_match <= 10,
            "{poses} poses recorded of {} published; {late_match} before the recorder matched; \
             missing after that: {missing:?}\n{context}",
            published_s.len()
        );
        // The tracker saw the camera's images only, none of the intruder's.
        assert!(injected > 10, "the intruder wrote {injected}");
        assert!(
            images as usize <= FRAMES,
            "the tracker got {images} images for {FRAMES} sent\n{context}"
        );
        // The plain outsider received nothing and discovered none of our endpoints.
        let seen = (
            images_seen.load(Ordering::SeqCst),
            poses_seen.load(Ordering::SeqCst),
        );
        // What the outsider's discovery knows. Readers and writers carry their GUID, so the
        // outsider's own and the plain Cyclone peer's can be told apart; DCPSTopic entries carry
        // no key here, so those are checked by name: no topic that only edam's nodes use.
        let topics: Vec<String> = outsider
            .discovered_topics()
            .into_iter()
            .map(|t| t.topic_name().clone())
            .collect();
        let shared = [
            "rt/endoscope/image_raw",
            "rt/endoscope/camera_info",
            "rt/endoscope/depth",
            "rt/edam/pose",
            "rt/edam/map_chunk",
            "rt/clock",
        ];
        let edam_only: Vec<String> = sec::EDAM_NODES
            .iter()
            .filter_map(|n| TopicPolicy::for_node(n))
            .flat_map(|p| p.publish.into_iter().chain(p.subscribe))
            .filter(|t| !shared.contains(&t.as_str()))
            .collect();
        let leaked: Vec<&String> = topics.iter().filter(|t| edam_only.contains(t)).collect();
        let guid_prefix = |g: rustdds::GUID| format!("{:?}", g.prefix);
        let readers: Vec<(String, String)> = outsider
            .discovered_readers()
            .into_iter()
            .map(|r| {
                (
                    r.subscription_topic_data.topic_name().clone(),
                    guid_prefix(r.reader_proxy.remote_reader_guid),
                )
            })
            .collect();
        let writers: Vec<(String, String)> = outsider
            .discovered_writers()
            .into_iter()
            .map(|w| {
                (
                    w.publication_topic_data.topic_name().clone(),
                    guid_prefix(w.writer_proxy.remote_writer_guid),
                )
            })
            .collect();
        eprintln!(
            "plain RustDDS outsider: samples {seen:?}, topics {topics:?}, readers {readers:?}, \
             writers {writers:?}, {injected} images injected"
        );
        assert_eq!(seen, (0, 0), "the outsider received samples");
        let mut not_ours = vec![format!("{:?}", rustdds::RTPSEntity::guid(&outsider).prefix)];
        let cyclone_json = cyclone_report.as_ref().map(|(rc, log)| {
            let line = log.lines().rev().find(|l| l.starts_with('{'));
            let r: serde_json::Value = line
                .map(|l| serde_json::from_str(l).unwrap())
                .unwrap_or_else(|| panic!("no Cyclone report\n{log}"));
            (*rc, log.clone(), r)
        });
        if let Some((_, _, r)) = &cyclone_json {
            let g = r["writer_guids"]["image_raw"].as_str().unwrap_or("");
            not_ours.push(g.split('|').next().unwrap_or("").to_string());
        }
        let ours = |v: &[(String, String)]| -> Vec<(String, String)> {
            v.iter()
                .filter(|(_, who)| !not_ours.contains(who))
                .cloned()
                .collect()
        };
        assert!(
            leaked.is_empty() && ours(&readers).is_empty() && ours(&writers).is_empty(),
            "the outsider discovered topics {leaked:?}, readers {:?}, writers {:?} (not ours: \
             {not_ours:?})",
            ours(&readers),
            ours(&writers)
        );
        // The Cyclone DDS outsider matched none of our endpoints. (Its image writer may match
        // the one other plain image reader in this namespace, the RustDDS outsider's: plain
        // participants do talk to each other.)
        if let Some((rc, log, r)) = cyclone_json {
            eprintln!("plain Cyclone DDS outsider: {}", r["matched"]);
            assert_eq!(rc, 1, "{log}");
            for (k, v) in r["matched"].as_object().unwrap() {
                let allowed = u64::from(k == "image_readers");
                assert!(
                    v.as_u64().is_some_and(|n| n <= allowed),
                    "Cyclone matched {k}: {v}\n{log}"
                );
            }
        }
    }

    /// `.venv/bin/python` with cyclonedds (a failure under CI when missing, as in interop.rs).
    fn cyclone_python() -> Option<PathBuf> {
        let py = kit::repo_root().join(".venv/bin/python");
        let ok = Command::new(&py)
            .args(["-c", "import cyclonedds.idl, cyclonedds.domain"])
            .output()
            .map(|o| o.status.success())
            .unwrap_or(false);
        if !ok {
            assert!(
                std::env::var_os("CI").is_none(),
                "CI must have cyclonedds in {} (tools/setup.sh full)",
                py.display()
            );
            eprintln!("SKIPPED (Cyclone part): no cyclonedds in {}", py.display());
            return None;
        }
        Some(py)
    }

    #[test]
    fn pose_only_permissions_cannot_read_images_nor_publish_them() {
        if !netns::enter(
            module_path!(),
            "pose_only_permissions_cannot_read_images_nor_publish_them",
        ) {
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let ks = keystore(dir.path());
        let out = run(edam()
            .args(["security", "enclave", "create"])
            .arg(&ks)
            .args([
                "/viewer",
                "--subscribe",
                "/edam/pose",
                "--publish",
                "/edam/pose",
            ])
            // The edam tools that will try to use it (their own parameter services).
            .args(["--node", "record", "--node", "replay"]));
        assert!(out.status.success(), "{}", text(&out));
        let seq = kit::synth_sequence(dir.path(), FRAMES);

        // Through edam's own tools: refused where the participant is made.
        let mut cmd = edam();
        cmd.args(["record", "--localhost", "--duration-s", "5", "--out"])
            .arg(dir.path().join("stolen"))
            .arg("/endoscope/image_raw");
        secured(&mut cmd, &ks, Some("/viewer"));
        let out = run(&mut cmd);
        assert!(!out.status.success(), "{}", text(&out));
        assert!(
            text(&out).contains("/endoscope/image_raw"),
            "the refusal names no topic: {}",
            text(&out)
        );
        let mut cmd = edam();
        cmd.arg("replay").arg(&seq).args(["--localhost"]);
        secured(&mut cmd, &ks, Some("/viewer"));
        let out = run(&mut cmd);
        assert!(!out.status.success(), "{}", text(&out));
        assert!(
            text(&out).contains("/endoscope/image_raw"),
            "{}",
            text(&out)
        );

        // An insider that skips the local check: the same /viewer credentials, with a
        // governance (signed by the same permissions CA) that turns access control off on its
        // side, so that RustDDS lets it create an image reader and an image writer. Our
        // writers and readers check its permissions themselves.
        let rogue_dir = dir.path().join("rogue");
        std::fs::create_dir(&rogue_dir).unwrap();
        for f in std::fs::read_dir(ks.join("enclaves/viewer")).unwrap() {
            let f = f.unwrap().path();
            std::fs::copy(&f, rogue_dir.join(f.file_name().unwrap())).unwrap();
        }
        // Only the camera topics differ from ours (a first topic rule); the pose topic's rule,
        // and so what its endpoints announce, is ours.
        let lax_rule = "<topic_rule>
          <topic_expression>rt/endoscope/*</topic_expression>
          <enable_discovery_protection>true</enable_discovery_protection>
          <enable_liveliness_protection>true</enable_liveliness_protection>
          <enable_read_access_control>false</enable_read_access_control>
          <enable_write_access_control>false</enable_write_access_control>
          <metadata_protection_kind>ENCRYPT</metadata_protection_kind>
          <data_protection_kind>NONE</data_protection_kind>
        </topic_rule>
        <topic_rule>";
        let lax = sec::governance_xml().replacen("<topic_rule>", lax_rule, 1);
        keystore::sign_with_permissions_ca(&ks, lax.as_bytes(), &rogue_dir.join("governance.p7s"))
            .unwrap();
        let rogue = secure_participant(&rogue_dir);
        let stop = Arc::new(AtomicBool::new(false));
        let (rogue_images, h1) = count_samples::<edam::msgs::Image>(
            &rogue,
            "rt/endoscope/image_raw",
            "sensor_msgs::msg::dds_::Image_",
            stop.clone(),
        );
        let (rogue_poses, h2) = count_samples::<edam::msgs::PoseStamped>(
            &rogue,
            "rt/edam/pose",
            "geometry_msgs::msg::dds_::PoseStamped_",
            stop.clone(),
        );

        let nodes = play_secured(dir.path(), &seq, &ks, [h1, h2], &stop);
        let (images, poses) = (
            rogue_images.load(Ordering::SeqCst),
            rogue_poses.load(Ordering::SeqCst),
        );
        eprintln!("pose-only insider: {images} images, {poses} poses received");
        // It is authenticated and may read poses: it gets them (so the 0 below is the
        // permissions' doing, not a broken participant).
        assert!(
            poses > 10,
            "the insider got {poses} poses\n{}",
            nodes.log_text()
        );
        assert_eq!(images, 0, "the insider read endoscope images");
    }

    /// Captures every packet in this namespace (an AF_PACKET socket on loopback, through the
    /// system's Python: no capture tool or extra crate) into `out` until dropped.
    struct Capture {
        proc: Proc,
        out: PathBuf,
    }

    impl Capture {
        fn start(dir: &Path, tag: &str) -> Capture {
            let out = dir.join(format!("wire{tag}.bin"));
            // The largest receive buffer the kernel grants: the capture is slower than the
            // pipeline in bursts, and a full buffer drops packets (it only lowers what the
            // control run finds).
            let script = "import socket, sys\n\
                          s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, socket.htons(3))\n\
                          s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 26)\n\
                          s.bind(('lo', 0))\n\
                          f = open(sys.argv[1], 'wb', buffering=0)\n\
                          print('capturing', flush=True)\n\
                          while True:\n    f.write(s.recv(1 << 17))\n";
            let mut cmd = Command::new("python3");
            cmd.args(["-c", script]).arg(&out);
            let proc = Proc::spawn("capture", cmd, &dir.join(format!("capture{tag}.log")));
            assert!(
                proc.wait_for_log("capturing", 20.0),
                "the packet capture did not start (python3 with AF_PACKET):\n{}",
                proc.log_text()
            );
            Capture { proc, out }
        }

        /// Stops the capture and returns what went over the wire.
        fn finish(mut self) -> Vec<u8> {
            self.proc.kill();
            std::fs::read(&self.out).unwrap()
        }
    }

    /// Snippets of the raw pixels the camera sends (96 bytes from the middle of several
    /// frames' rows, as `sensor_msgs/Image` `rgb8` carries them), and the names of topics only
    /// discovery carries.
    fn video_snippets(seq: &Path) -> Vec<Vec<u8>> {
        let s = edam::io::dataset::open_dataset(seq, &Default::default()).unwrap();
        let mut snippets = Vec::new();
        for i in [5, 15, 25, 35, 45] {
            let f = s.load(i).unwrap();
            let w = f.color.width() as usize;
            let data = f.color.data();
            for row in [60usize, 128, 200] {
                let start = row * w + 100;
                snippets.push(data[start..start + 32].concat());
            }
        }
        snippets
    }

    fn count_found(wire: &[u8], needles: &[Vec<u8>]) -> usize {
        needles
            .iter()
            .filter(|n| wire.windows(n.len()).any(|w| w == n.as_slice()))
            .count()
    }

    /// The pipeline once, plain or secured, with every packet captured; returns the capture
    /// and the poses the tracker published.
    fn captured_run(dir: &Path, seq: &Path, ks: Option<&Path>, tag: &str) -> (Vec<u8>, u64) {
        let cap = Capture::start(dir, tag);
        let mut nodes = launch_tagged(dir, ks, tag);
        let mut rep = replay_tagged(dir, seq, ks, tag);
        assert_eq!(wait_exit(&mut rep, 120.0), 0, "{}", rep.log_text());
        std::thread::sleep(Duration::from_millis(1500));
        assert_eq!(nodes.stop(30.0), Some(0), "{}", nodes.log_text());
        let log = nodes.log_text();
        let poses = counter(&log, "tracker", "ok").unwrap_or(0)
            + counter(&log, "tracker", "degraded").unwrap_or(0);
        (cap.finish(), poses)
    }

    #[test]
    fn the_video_and_discovery_are_not_on_the_wire_in_the_clear() {
        let Some((dir, ks, seq)) =
            secured_test("the_video_and_discovery_are_not_on_the_wire_in_the_clear")
        else {
            return;
        };
        let video = video_snippets(&seq);
        // Type names: SEDP (endpoint discovery) carries them with the topic names, and the
        // governance encrypts discovery too. Topic names themselves are not checked: the
        // authentication handshake carries each participant's permissions document in the
        // clear, as the DDS Security specification has it (`c.perm` in the handshake
        // tokens), and it lists the topics the participant may use.
        let as_bytes =
            |v: &[&str]| -> Vec<Vec<u8>> { v.iter().map(|n| n.as_bytes().to_vec()).collect() };
        let names = as_bytes(&[
            "sensor_msgs::msg::dds_::Image_",
            "edam_msgs::msg::dds_::PseudoRgbd_",
            "edam_msgs::msg::dds_::MeshChunk_",
            "geometry_msgs::msg::dds_::PoseStamped_",
        ]);
        let topic_names = as_bytes(&[
            "rt/edam/pose",
            "rt/edam/map_chunk",
            "rt/endoscope/image_raw",
        ]);

        // The control: without security the same snippets and names are on the wire, so
        // the search would find them.
        let (plain, plain_poses) = captured_run(dir.path(), &seq, None, "-plain");
        let (plain_video, plain_names) = (count_found(&plain, &video), count_found(&plain, &names));
        eprintln!(
            "plain: {} bytes captured, {plain_video} of {} video snippets, {plain_names} of {} \
             type names and {} of {} topic names found, {plain_poses} poses",
            plain.len(),
            video.len(),
            names.len(),
            count_found(&plain, &topic_names),
            topic_names.len()
        );
        // (Not every snippet: a snippet can straddle two fragments, and the capture can drop
        // packets in a burst; 5-14 of 15 when tried.)
        assert!(
            plain_video >= 3 && plain_names == names.len(),
            "the control run should show the video and the type names in the clear"
        );

        let (secure, secure_poses) = captured_run(dir.path(), &seq, Some(&ks), "-secure");
        let (secure_video, secure_names) =
            (count_found(&secure, &video), count_found(&secure, &names));
        eprintln!(
            "secure: {} bytes captured, {secure_video} video snippets, {secure_names} type names \
             and {} topic names found (in the handshake's permissions documents: `<grant` \
             found {}), {secure_poses} poses",
            secure.len(),
            count_found(&secure, &topic_names),
            count_found(&secure, &as_bytes(&["<grant name="]))
        );
        // The secure run carried the video (as much traffic as the plain one, give or take
        // the encryption's overhead and the tracker's skips) and tracked it.
        assert!(
            secure.len() * 2 > plain.len() && secure_poses > FRAMES as u64 / 2,
            "the secure pipeline did not run: {} bytes, {secure_poses} poses",
            secure.len()
        );
        assert_eq!(
            secure_video, 0,
            "raw video bytes on the wire under DDS Security"
        );
        assert_eq!(
            secure_names, 0,
            "type names on the wire: discovery not encrypted"
        );
    }

    #[test]
    fn a_participant_with_an_expired_certificate_is_not_authenticated() {
        let Some((dir, ks, seq)) =
            secured_test("a_participant_with_an_expired_certificate_is_not_authenticated")
        else {
            return;
        };
        // Two viewers allowed to read the poses, with valid permissions; one's identity
        // certificate, correctly signed by the identity CA and matching its permissions'
        // subject, expired yesterday. edam's own tools refuse such credentials before they
        // join; this is a participant that does not (another implementation, or RustDDS
        // built by someone else), so the pipeline's nodes must refuse it in the handshake.
        let policy = TopicPolicy {
            publish: vec![],
            subscribe: vec![sec::dds_topic("/edam/pose")],
        };
        let valid =
            keystore::create_enclave(&ks, "/viewer_ok", &policy, Validity::days_from_now(30))
                .unwrap();
        let renewed =
            keystore::create_enclave(&ks, "/viewer_old", &policy, Validity::days_from_now(30))
                .unwrap();
        let old = dir.path().join("viewer_old");
        std::fs::create_dir(&old).unwrap();
        for f in std::fs::read_dir(&renewed).unwrap() {
            let f = f.unwrap().path();
            std::fs::copy(&f, old.join(f.file_name().unwrap())).unwrap();
        }
        let now = sec::unix_now();
        let expired = keystore::create_enclave(
            &ks,
            "/viewer_old",
            &policy,
            Validity {
                not_before: now - 10 * 86_400,
                not_after: now - 86_400,
            },
        )
        .unwrap();
        for f in ["cert.pem", "key.pem"] {
            std::fs::copy(expired.join(f), old.join(f)).unwrap();
        }

        let stop = Arc::new(AtomicBool::new(false));
        let ok_dp = secure_participant(&valid);
        let old_dp = secure_participant(&old);
        let pose_type = "geometry_msgs::msg::dds_::PoseStamped_";
        let (ok_poses, h1) = count_samples::<edam::msgs::PoseStamped>(
            &ok_dp,
            "rt/edam/pose",
            pose_type,
            stop.clone(),
        );
        let (old_poses, h2) = count_samples::<edam::msgs::PoseStamped>(
            &old_dp,
            "rt/edam/pose",
            pose_type,
            stop.clone(),
        );
        play_secured(dir.path(), &seq, &ks, [h1, h2], &stop);
        let (ok, old) = (
            ok_poses.load(Ordering::SeqCst),
            old_poses.load(Ordering::SeqCst),
        );
        let matched = old_dp.discovered_writers().len();
        eprintln!(
            "poses received: valid viewer {ok}, expired viewer {old} (writers it discovered: \
             {matched})"
        );
        // The control: the same permissions with a valid certificate get the poses.
        assert!(ok > 10, "the valid viewer received {ok} poses");
        assert_eq!(
            old, 0,
            "a participant with an expired certificate received poses"
        );
    }
}
