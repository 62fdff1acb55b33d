//! Keystores and enclaves in the layout of `ros2 security` (`create_keystore`,
//! `create_enclave`), made with OpenSSL through the `openssl` crate, and the checks a node
//! runs on its enclave before it joins.
//!
//! ```text
//! KEYSTORE/
//!   public/identity_ca.cert.pem  public/permissions_ca.cert.pem
//!   private/identity_ca.key.pem  private/permissions_ca.key.pem      (0600, stay with IT)
//!   enclaves/governance.xml  enclaves/governance.p7s
//!   enclaves/edam/<node>/cert.pem key.pem permissions.xml permissions.p7s
//!                        governance.p7s identity_ca.cert.pem permissions_ca.cert.pem
//! ```
//!
//! Unlike `ros2 security`, which makes one CA and links both names to it, the identity CA
//! (who may join) and the permissions CA (what they may do) are two keys: a leaked identity
//! CA key cannot widen anyone's permissions. Keys are ECDSA P-256, signatures SHA-256 (what
//! RustDDS verifies). An enclave folder holds copies, not links, so it alone can be deployed
//! to the machine that runs the node, without `private/`.

use std::path::{Path, PathBuf};

use openssl::asn1::{Asn1Integer, Asn1Time};
use openssl::bn::BigNum;
use openssl::ec::{EcGroup, EcKey};
use openssl::hash::MessageDigest;
use openssl::nid::Nid;
use openssl::pkcs7::{Pkcs7, Pkcs7Flags};
use openssl::pkey::{PKey, Private};
use openssl::stack::Stack;
use openssl::x509::extension::{BasicConstraints, KeyUsage, SubjectKeyIdentifier};
use openssl::x509::store::X509StoreBuilder;
use openssl::x509::{X509, X509Builder, X509Name, X509NameBuilder};

use super::{
    ENCLAVE_FILES, SecurityError, TopicPolicy, enclave_dir, governance_xml, parse_iso_utc,
    permissions_xml,
};

/// A validity window, Unix seconds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Validity {
    /// First valid second.
    pub not_before: i64,
    /// Last valid second.
    pub not_after: i64,
}

impl Validity {
    /// From now for `days` days.
    pub fn days_from_now(days: u32) -> Self {
        let now = super::unix_now();
        Self {
            not_before: now,
            not_after: now + i64::from(days) * 86_400,
        }
    }
}

fn ssl(
    path: &Path,
    what: &str,
) -> impl FnOnce(openssl::error::ErrorStack) -> SecurityError + use<> {
    let path = path.to_path_buf();
    let what = what.to_string();
    move |e| SecurityError::Keystore {
        path,
        what: format!("{what}: {e}"),
    }
}

fn write_file(path: &Path, bytes: &[u8], private: bool) -> Result<(), SecurityError> {
    use std::io::Write as _;
    use std::os::unix::fs::OpenOptionsExt as _;
    let err = |e: std::io::Error| SecurityError::Keystore {
        path: path.to_path_buf(),
        what: format!("cannot write: {e}"),
    };
    // Private keys are created 0600 from the start, never readable by others in between.
    let mode = if private { 0o600 } else { 0o644 };
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(mode)
        .open(path)
        .map_err(err)?;
    f.write_all(bytes).map_err(err)
}

fn read_file(enclave: &str, path: &Path, what: &str) -> Result<Vec<u8>, SecurityError> {
    std::fs::read(path).map_err(|e| SecurityError::File {
        enclave: enclave.to_string(),
        path: path.to_path_buf(),
        what: format!(
            "cannot read {what}: {e} (an enclave has the files `ros2 security create_enclave` \
             or `edam security enclave create` writes)"
        ),
    })
}

fn mkdir(path: &Path, mode: u32) -> Result<(), SecurityError> {
    use std::os::unix::fs::DirBuilderExt as _;
    std::fs::DirBuilder::new()
        .recursive(true)
        .mode(mode)
        .create(path)
        .map_err(|e| SecurityError::Keystore {
            path: path.to_path_buf(),
            what: format!("cannot create the folder: {e}"),
        })
}

fn new_key(path: &Path) -> Result<PKey<Private>, SecurityError> {
    let group = EcGroup::from_curve_name(Nid::X9_62_PRIME256V1).map_err(ssl(path, "P-256"))?;
    let ec = EcKey::generate(&group).map_err(ssl(path, "key generation"))?;
    PKey::from_ec_key(ec).map_err(ssl(path, "key generation"))
}

fn name(cn: &str, path: &Path) -> Result<X509Name, SecurityError> {
    let mut b = X509NameBuilder::new().map_err(ssl(path, "name"))?;
    b.append_entry_by_nid(Nid::COMMONNAME, cn)
        .map_err(ssl(path, &format!("subject CN={cn}")))?;
    Ok(b.build())
}

/// A certificate for `subject_cn` with `key`, signed by `issuer` (`None`: self-signed CA).
fn certificate(
    subject_cn: &str,
    key: &PKey<Private>,
    issuer: Option<(&X509, &PKey<Private>)>,
    validity: Validity,
    path: &Path,
) -> Result<X509, SecurityError> {
    let e = |what: &str| ssl(path, what);
    let mut b = X509Builder::new().map_err(e("certificate"))?;
    b.set_version(2).map_err(e("version"))?;
    let mut serial = BigNum::new().map_err(e("serial"))?;
    serial
        .rand(127, openssl::bn::MsbOption::MAYBE_ZERO, false)
        .map_err(e("serial"))?;
    let serial = Asn1Integer::from_bn(&serial).map_err(e("serial"))?;
    b.set_serial_number(&serial).map_err(e("serial"))?;
    let subject = name(subject_cn, path)?;
    b.set_subject_name(&subject).map_err(e("subject"))?;
    match issuer {
        Some((ca, _)) => b.set_issuer_name(ca.subject_name()),
        None => b.set_issuer_name(&subject),
    }
    .map_err(e("issuer"))?;
    let nb = Asn1Time::from_unix(validity.not_before).map_err(e("not before"))?;
    let na = Asn1Time::from_unix(validity.not_after).map_err(e("not after"))?;
    b.set_not_before(&nb).map_err(e("not before"))?;
    b.set_not_after(&na).map_err(e("not after"))?;
    b.set_pubkey(key).map_err(e("public key"))?;
    let is_ca = issuer.is_none();
    let mut bc = BasicConstraints::new();
    bc.critical();
    if is_ca {
        bc.ca();
    }
    b.append_extension(bc.build().map_err(e("basic constraints"))?)
        .map_err(e("basic constraints"))?;
    let mut ku = KeyUsage::new();
    ku.critical().digital_signature();
    if is_ca {
        ku.key_cert_sign().crl_sign();
    } else {
        ku.key_agreement();
    }
    b.append_extension(ku.build().map_err(e("key usage"))?)
        .map_err(e("key usage"))?;
    let ski = SubjectKeyIdentifier::new()
        .build(&b.x509v3_context(issuer.map(|(ca, _)| ca.as_ref()), None))
        .map_err(e("subject key id"))?;
    b.append_extension(ski).map_err(e("subject key id"))?;
    let signer = issuer.map_or(key, |(_, k)| k);
    b.sign(signer, MessageDigest::sha256())
        .map_err(e("signing"))?;
    Ok(b.build())
}

/// `document` signed by `signer` as `openssl smime -sign -text` (and `ros2 security`) write
/// it: S/MIME multipart/signed, detached, the signer certificate included.
pub fn sign_document(
    document: &[u8],
    signer: &X509,
    key: &PKey<Private>,
    path: &Path,
) -> Result<Vec<u8>, SecurityError> {
    let flags = Pkcs7Flags::TEXT | Pkcs7Flags::DETACHED;
    let certs = Stack::new().map_err(ssl(path, "signing"))?;
    let p7 = Pkcs7::sign(signer, key, &certs, document, flags).map_err(ssl(path, "signing"))?;
    p7.to_smime(document, flags).map_err(ssl(path, "S/MIME"))
}

/// The CA pair `private/<which>.key.pem`, `public/<which>.cert.pem` of `keystore`.
pub fn load_ca(keystore: &Path, which: &str) -> Result<(X509, PKey<Private>), SecurityError> {
    let cert_path = keystore.join("public").join(format!("{which}.cert.pem"));
    let key_path = keystore.join("private").join(format!("{which}.key.pem"));
    let read = |p: &Path| {
        std::fs::read(p).map_err(|e| SecurityError::Keystore {
            path: p.to_path_buf(),
            what: format!("cannot read ({e}): is {} a keystore?", keystore.display()),
        })
    };
    let cert =
        X509::from_pem(&read(&cert_path)?).map_err(ssl(&cert_path, "not a PEM certificate"))?;
    let key = PKey::private_key_from_pem(&read(&key_path)?)
        .map_err(ssl(&key_path, "not a PEM private key"))?;
    Ok((cert, key))
}

/// Creates keystore `dir`: the identity and permissions CAs (`days` days) and the signed
/// governance. Refuses to overwrite an existing keystore.
pub fn create_keystore(dir: &Path, days: u32) -> Result<(), SecurityError> {
    let public = dir.join("public");
    let private = dir.join("private");
    let enclaves = dir.join("enclaves");
    for existing in [
        public.join("identity_ca.cert.pem"),
        private.join("identity_ca.key.pem"),
        enclaves.join("governance.p7s"),
    ] {
        if existing.exists() {
            return Err(SecurityError::Keystore {
                path: existing,
                what: "exists: refusing to overwrite a keystore (its enclaves would stop \
                       verifying); choose another folder"
                    .into(),
            });
        }
    }
    mkdir(dir, 0o755)?;
    mkdir(&public, 0o755)?;
    mkdir(&private, 0o700)?;
    mkdir(&enclaves, 0o755)?;
    let validity = Validity::days_from_now(days);
    for (which, cn) in [
        ("identity_ca", "edam identity CA"),
        ("permissions_ca", "edam permissions CA"),
    ] {
        let key_path = private.join(format!("{which}.key.pem"));
        let cert_path = public.join(format!("{which}.cert.pem"));
        let key = new_key(&key_path)?;
        let cert = certificate(cn, &key, None, validity, &cert_path)?;
        write_file(
            &key_path,
            &key.private_key_to_pem_pkcs8()
                .map_err(ssl(&key_path, "PEM"))?,
            true,
        )?;
        write_file(
            &cert_path,
            &cert.to_pem().map_err(ssl(&cert_path, "PEM"))?,
            false,
        )?;
    }
    let (pca, pkey) = load_ca(dir, "permissions_ca")?;
    let gov = governance_xml();
    let gov_path = enclaves.join("governance.p7s");
    write_file(&enclaves.join("governance.xml"), gov.as_bytes(), false)?;
    write_file(
        &gov_path,
        &sign_document(gov.as_bytes(), &pca, &pkey, &gov_path)?,
        false,
    )?;
    Ok(())
}

/// Creates enclave `enclave` (`/edam/tracker`) in `keystore` with permissions `policy`, its
/// certificate and permissions valid for `validity`. Returns the enclave folder. An existing
/// enclave is replaced (a renewal).
pub fn create_enclave(
    keystore: &Path,
    enclave: &str,
    policy: &TopicPolicy,
    validity: Validity,
) -> Result<PathBuf, SecurityError> {
    let dir = enclave_dir(keystore, enclave)?;
    let (ica, ikey) = load_ca(keystore, "identity_ca")?;
    let (pca, pkey) = load_ca(keystore, "permissions_ca")?;
    let gov_src = keystore.join("enclaves").join("governance.p7s");
    let gov = std::fs::read(&gov_src).map_err(|e| SecurityError::Keystore {
        path: gov_src.clone(),
        what: format!("cannot read ({e}): is {} a keystore?", keystore.display()),
    })?;
    mkdir(&dir, 0o755)?;
    let key_path = dir.join("key.pem");
    let cert_path = dir.join("cert.pem");
    let key = new_key(&key_path)?;
    let cert = certificate(enclave, &key, Some((&ica, &ikey)), validity, &cert_path)?;
    write_file(
        &key_path,
        &key.private_key_to_pem_pkcs8()
            .map_err(ssl(&key_path, "PEM"))?,
        true,
    )?;
    write_file(
        &cert_path,
        &cert.to_pem().map_err(ssl(&cert_path, "PEM"))?,
        false,
    )?;
    let subject = format!("CN={enclave}");
    let perms = permissions_xml(&subject, policy, validity.not_before, validity.not_after);
    let perms_path = dir.join("permissions.p7s");
    write_file(&dir.join("permissions.xml"), perms.as_bytes(), false)?;
    write_file(
        &perms_path,
        &sign_document(perms.as_bytes(), &pca, &pkey, &perms_path)?,
        false,
    )?;
    write_file(&dir.join("governance.p7s"), &gov, false)?;
    for which in ["identity_ca", "permissions_ca"] {
        let src = keystore.join("public").join(format!("{which}.cert.pem"));
        let bytes = std::fs::read(&src).map_err(|e| SecurityError::Keystore {
            path: src.clone(),
            what: format!("cannot read: {e}"),
        })?;
        write_file(&dir.join(format!("{which}.cert.pem")), &bytes, false)?;
    }
    Ok(dir)
}

/// Signs `document` (a governance or permissions XML) with the permissions CA of `keystore`
/// into `out` (`.p7s`): for a hand-edited document.
pub fn sign_with_permissions_ca(
    keystore: &Path,
    document: &[u8],
    out: &Path,
) -> Result<(), SecurityError> {
    let (pca, pkey) = load_ca(keystore, "permissions_ca")?;
    write_file(out, &sign_document(document, &pca, &pkey, out)?, false)
}

fn bad(enclave: &str, path: &Path, what: impl Into<String>) -> SecurityError {
    SecurityError::File {
        enclave: enclave.to_string(),
        path: path.to_path_buf(),
        what: what.into(),
    }
}

fn pem_cert(enclave: &str, path: &Path, what: &str) -> Result<X509, SecurityError> {
    let bytes = read_file(enclave, path, what)?;
    X509::from_pem(&bytes).map_err(|e| {
        bad(
            enclave,
            path,
            format!("{what} is not a PEM X.509 certificate (tampered or truncated?): {e}"),
        )
    })
}

fn check_dates(
    enclave: &str,
    path: &Path,
    what: &str,
    cert: &X509,
    now: i64,
) -> Result<(), SecurityError> {
    let now_t = Asn1Time::from_unix(now).map_err(|e| bad(enclave, path, e.to_string()))?;
    let before = cert
        .not_before()
        .compare(&now_t)
        .map_err(|e| bad(enclave, path, e.to_string()))?;
    let after = cert
        .not_after()
        .compare(&now_t)
        .map_err(|e| bad(enclave, path, e.to_string()))?;
    if before == std::cmp::Ordering::Greater {
        return Err(bad(
            enclave,
            path,
            format!(
                "{what} is not valid yet: valid from {} (check the clock)",
                cert.not_before()
            ),
        ));
    }
    if after == std::cmp::Ordering::Less {
        return Err(bad(
            enclave,
            path,
            format!(
                "{what} expired on {}: renew it (`edam security enclave create`)",
                cert.not_after()
            ),
        ));
    }
    Ok(())
}

/// Verifies S/MIME document `path` against `ca` (the signer must be that certificate; no
/// certificate carried in the message is trusted) and returns its content.
fn verified_document(
    enclave: &str,
    path: &Path,
    what: &str,
    ca: &X509,
    ca_path: &Path,
) -> Result<Vec<u8>, SecurityError> {
    let bytes = read_file(enclave, path, what)?;
    let (p7, content) = Pkcs7::from_smime(&bytes).map_err(|e| {
        bad(
            enclave,
            path,
            format!("{what} is not an S/MIME signed document (openssl smime -sign -text): {e}"),
        )
    })?;
    let mut certs = Stack::new().map_err(|e| bad(enclave, path, e.to_string()))?;
    certs
        .push(ca.clone())
        .map_err(|e| bad(enclave, path, e.to_string()))?;
    let store = X509StoreBuilder::new()
        .map_err(|e| bad(enclave, path, e.to_string()))?
        .build();
    let mut out = Vec::new();
    p7.verify(
        &certs,
        &store,
        content.as_deref(),
        Some(&mut out),
        Pkcs7Flags::NOINTERN | Pkcs7Flags::NOVERIFY | Pkcs7Flags::TEXT,
    )
    .map_err(|e| {
        bad(
            enclave,
            path,
            format!(
                "{what} is not signed by the permissions CA {} (signed by another CA, or \
                 altered after signing): {e}",
                ca_path.display()
            ),
        )
    })?;
    Ok(out)
}

fn xml_text<'a>(xml: &'a str, tag: &str) -> Option<&'a str> {
    let open = format!("<{tag}>");
    let close = format!("</{tag}>");
    let start = xml.find(&open)? + open.len();
    let end = start + xml[start..].find(&close)?;
    Some(xml[start..end].trim())
}

/// See [`super::check_enclave`].
pub fn check_enclave(enclave: &str, dir: &Path, now: i64) -> Result<(), SecurityError> {
    if !dir.is_dir() {
        return Err(bad(
            enclave,
            dir,
            format!(
                "no such enclave folder (create it with `edam security enclave create \
                 KEYSTORE {enclave}`, or set ROS_SECURITY_KEYSTORE / \
                 ROS_SECURITY_ENCLAVE_OVERRIDE)"
            ),
        ));
    }
    for (file, what) in ENCLAVE_FILES {
        let p = dir.join(file);
        if !p.is_file() {
            return Err(bad(
                enclave,
                &p,
                format!("missing: expected {what} (as `ros2 security create_enclave` writes it)"),
            ));
        }
    }
    let p = |f: &str| dir.join(f);
    let ica_path = p("identity_ca.cert.pem");
    let ica = pem_cert(enclave, &ica_path, "the identity CA certificate")?;
    check_dates(enclave, &ica_path, "the identity CA certificate", &ica, now)?;
    let cert_path = p("cert.pem");
    let cert = pem_cert(enclave, &cert_path, "the identity certificate")?;
    let ica_key = ica
        .public_key()
        .map_err(|e| bad(enclave, &ica_path, e.to_string()))?;
    if !cert.verify(&ica_key).unwrap_or(false) {
        return Err(bad(
            enclave,
            &cert_path,
            format!(
                "the identity certificate does not verify against the identity CA {} \
                 (tampered, or issued by another CA)",
                ica_path.display()
            ),
        ));
    }
    check_dates(enclave, &cert_path, "the identity certificate", &cert, now)?;
    let key_path = p("key.pem");
    let key = PKey::private_key_from_pem(&read_file(enclave, &key_path, "the private key")?)
        .map_err(|e| {
            bad(
                enclave,
                &key_path,
                format!("not a PEM private key (an encrypted key is not supported): {e}"),
            )
        })?;
    let cert_key = cert
        .public_key()
        .map_err(|e| bad(enclave, &cert_path, e.to_string()))?;
    if !cert_key.public_eq(&key) {
        return Err(bad(
            enclave,
            &key_path,
            format!("this key does not belong to {}", cert_path.display()),
        ));
    }
    let pca_path = p("permissions_ca.cert.pem");
    let pca = pem_cert(enclave, &pca_path, "the permissions CA certificate")?;
    check_dates(
        enclave,
        &pca_path,
        "the permissions CA certificate",
        &pca,
        now,
    )?;
    verified_document(
        enclave,
        &p("governance.p7s"),
        "the governance document",
        &pca,
        &pca_path,
    )?;
    let perms_path = p("permissions.p7s");
    let perms = verified_document(
        enclave,
        &perms_path,
        "the permissions document",
        &pca,
        &pca_path,
    )?;
    let perms = String::from_utf8_lossy(&perms);
    // RustDDS checks this window too, but only says that no grant applies.
    if let (Some(nb), Some(na)) = (
        xml_text(&perms, "not_before"),
        xml_text(&perms, "not_after"),
    ) {
        match (parse_iso_utc(nb), parse_iso_utc(na)) {
            (Some(nb_t), _) if nb_t > now => {
                return Err(bad(
                    enclave,
                    &perms_path,
                    format!("the permissions are not valid before {nb} (UTC)"),
                ));
            }
            (_, Some(na_t)) if na_t < now => {
                return Err(bad(
                    enclave,
                    &perms_path,
                    format!(
                        "the permissions expired on {na} (UTC): renew them (`edam security \
                         enclave create`)"
                    ),
                ));
            }
            _ => {}
        }
    }
    Ok(())
}
