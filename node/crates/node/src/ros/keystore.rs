//! `defnet security create-keystore`: an SROS2 keystore in the layout of `ros2 security
//! create_keystore` + `create_enclave`, for machines without ROS 2 and for tests.
//!
//! ```text
//! DIR/public/ca.cert.pem            one CA (EC P-256), as ROS 2 makes it; identity_ca.cert.pem
//!                                   and permissions_ca.cert.pem are links to it
//! DIR/private/ca.key.pem            its key (PKCS#8), with the same two links
//! DIR/enclaves/governance.{xml,p7s} domain rules: join access control; discovery, liveliness,
//!                                   RTPS messages and submessages encrypted (payloads: see below)
//! DIR/enclaves/<enclave>/           cert.pem, key.pem (unencrypted PKCS#8, as RustDDS needs),
//!                                   permissions.{xml,p7s}, and links to the CA certificates
//!                                   and governance.p7s
//! ```
//!
//! Differences from the ROS 2 tool: ECDSA-signed S/MIME (RustDDS 0.15.1 does not verify
//! RSA-PSS); permissions allow every topic of the enclave's domain range rather than a policy
//! file's topics; `data_protection_kind NONE` under `metadata_protection_kind ENCRYPT`
//! (the submessage, payload included, is still encrypted): with payload protection RustDDS
//! 0.15.1 drops every fragmented sample, i.e. every message over 64 KB.

use openssl::asn1::{Asn1Integer, Asn1Time};
use openssl::bn::BigNum;
use openssl::ec::{EcGroup, EcKey};
use openssl::hash::MessageDigest;
use openssl::nid::Nid;
use openssl::pkcs7::{Pkcs7, Pkcs7Flags};
use openssl::pkey::{PKey, Private};
use openssl::stack::Stack;
use openssl::x509::extension::{BasicConstraints, KeyUsage};
use openssl::x509::{X509Builder, X509NameBuilder, X509};
use std::path::{Path, PathBuf};

/// Why the keystore could not be made.
#[derive(Debug, thiserror::Error)]
pub enum KeystoreError {
    #[error("{0} exists: the keystore is not overwritten")]
    Exists(PathBuf),
    #[error("enclave names are absolute paths like /defnet, got {0:?}")]
    EnclaveName(String),
    #[error("writing {path}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("OpenSSL")]
    Ssl(#[from] openssl::error::ErrorStack),
}

/// What to make.
#[derive(Debug, Clone)]
pub struct KeystoreOptions {
    /// Enclave paths (`/defnet`, `/robot/planner`).
    pub enclaves: Vec<String>,
    /// Days the certificates and permissions are valid from now.
    pub days: u32,
    /// DDS domains the governance and permissions cover (inclusive).
    pub domains: (u16, u16),
}

impl Default for KeystoreOptions {
    fn default() -> Self {
        KeystoreOptions {
            enclaves: vec!["/defnet".into()],
            days: 3650,
            domains: (0, 232),
        }
    }
}

fn write(path: &Path, bytes: &[u8]) -> Result<(), KeystoreError> {
    let io = |source| KeystoreError::Io {
        path: path.to_path_buf(),
        source,
    };
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(io)?;
    }
    std::fs::write(path, bytes).map_err(io)
}

fn link(target: &str, path: &Path) -> Result<(), KeystoreError> {
    std::os::unix::fs::symlink(target, path).map_err(|source| KeystoreError::Io {
        path: path.to_path_buf(),
        source,
    })
}

fn p256() -> Result<PKey<Private>, KeystoreError> {
    let group = EcGroup::from_curve_name(Nid::X9_62_PRIME256V1)?;
    Ok(PKey::from_ec_key(EcKey::generate(&group)?)?)
}

fn certificate(
    cn: &str,
    key: &PKey<Private>,
    issuer: Option<(&X509, &PKey<Private>)>,
    serial: u32,
    days: u32,
) -> Result<X509, KeystoreError> {
    let mut name = X509NameBuilder::new()?;
    name.append_entry_by_nid(Nid::COMMONNAME, cn)?;
    let name = name.build();
    let mut b = X509Builder::new()?;
    b.set_version(2)?;
    let bn = BigNum::from_u32(serial)?;
    let serial = Asn1Integer::from_bn(&bn)?;
    b.set_serial_number(&serial)?;
    b.set_subject_name(&name)?;
    b.set_pubkey(key)?;
    let (from, to) = (Asn1Time::days_from_now(0)?, Asn1Time::days_from_now(days)?);
    b.set_not_before(&from)?;
    b.set_not_after(&to)?;
    match issuer {
        None => {
            b.set_issuer_name(&name)?;
            b.append_extension(BasicConstraints::new().critical().ca().build()?)?;
            b.append_extension(
                KeyUsage::new()
                    .digital_signature()
                    .key_cert_sign()
                    .crl_sign()
                    .build()?,
            )?;
            b.sign(key, MessageDigest::sha256())?;
        }
        Some((ca, ca_key)) => {
            b.set_issuer_name(ca.subject_name())?;
            b.append_extension(BasicConstraints::new().build()?)?;
            b.sign(ca_key, MessageDigest::sha256())?;
        }
    }
    Ok(b.build())
}

/// `document` signed by `cert`/`key` as clear-signed S/MIME, as `openssl smime -sign -text`.
fn smime(document: &str, cert: &X509, key: &PKey<Private>) -> Result<Vec<u8>, KeystoreError> {
    let flags = Pkcs7Flags::TEXT | Pkcs7Flags::DETACHED;
    let chain: Stack<X509> = Stack::new()?;
    let p7 = Pkcs7::sign(cert, key, &chain, document.as_bytes(), flags)?;
    Ok(p7.to_smime(document.as_bytes(), flags)?)
}

/// The `<domains>` element of governance and permissions, indented by `indent` spaces.
fn domains_xml((lo, hi): (u16, u16), indent: usize) -> String {
    let pad = " ".repeat(indent);
    format!(
        "{pad}<domains>\n{pad}  <id_range>\n{pad}    <min>{lo}</min>\n{pad}    <max>{hi}</max>\n{pad}  </id_range>\n{pad}</domains>"
    )
}

fn governance(ids: (u16, u16)) -> String {
    format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-Security/20170901/omg_shared_ca_governance.xsd">
  <domain_access_rules>
    <domain_rule>
{}
      <allow_unauthenticated_participants>false</allow_unauthenticated_participants>
      <enable_join_access_control>true</enable_join_access_control>
      <discovery_protection_kind>ENCRYPT_WITH_ORIGIN_AUTHENTICATION</discovery_protection_kind>
      <liveliness_protection_kind>ENCRYPT_WITH_ORIGIN_AUTHENTICATION</liveliness_protection_kind>
      <rtps_protection_kind>ENCRYPT</rtps_protection_kind>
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
"#,
        domains_xml(ids, 6)
    )
}

fn permissions(enclave: &str, ids: (u16, u16), cert: &X509) -> String {
    // DDS Security's validity is UTC without a zone suffix.
    let when = |t: &openssl::asn1::Asn1TimeRef| {
        let d = Asn1Time::from_unix(0)
            .and_then(|epoch| epoch.diff(t))
            .map(|d| d.days as i64 * 86_400 + d.secs as i64)
            .unwrap_or(0);
        xsd_utc(d)
    };
    format!(
        r#"<?xml version="1.0" encoding="UTF-8"?>
<dds xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance" xsi:noNamespaceSchemaLocation="http://www.omg.org/spec/DDS-Security/20170901/omg_shared_ca_permissions.xsd">
  <permissions>
    <grant name="{enclave}">
      <subject_name>CN={enclave}</subject_name>
      <validity>
        <not_before>{}</not_before>
        <not_after>{}</not_after>
      </validity>
      <allow_rule>
{}
        <publish>
          <topics>
            <topic>*</topic>
          </topics>
        </publish>
        <subscribe>
          <topics>
            <topic>*</topic>
          </topics>
        </subscribe>
      </allow_rule>
      <default>DENY</default>
    </grant>
  </permissions>
</dds>
"#,
        when(cert.not_before()),
        when(cert.not_after()),
        domains_xml(ids, 8)
    )
}

/// Unix seconds as `YYYY-MM-DDThh:mm:ss` (UTC).
fn xsd_utc(secs: i64) -> String {
    chrono::DateTime::from_timestamp(secs, 0)
        .unwrap_or_default()
        .format("%Y-%m-%dT%H:%M:%S")
        .to_string()
}

/// Makes the keystore `dir` (which must not exist) with `opts.enclaves`.
pub fn create_keystore(dir: &Path, opts: &KeystoreOptions) -> Result<(), KeystoreError> {
    if dir.exists() {
        return Err(KeystoreError::Exists(dir.to_path_buf()));
    }
    for e in &opts.enclaves {
        let ok = e.starts_with('/')
            && e.len() > 1
            && e[1..]
                .split('/')
                .all(|p| !p.is_empty() && p != "." && p != "..");
        if !ok {
            return Err(KeystoreError::EnclaveName(e.clone()));
        }
    }
    let ca_key = p256()?;
    let ca = certificate("sros2CA", &ca_key, None, 1, opts.days)?;
    write(&dir.join("public/ca.cert.pem"), &ca.to_pem()?)?;
    write(
        &dir.join("private/ca.key.pem"),
        &ca_key.private_key_to_pem_pkcs8()?,
    )?;
    for role in ["identity_ca", "permissions_ca"] {
        link("ca.cert.pem", &dir.join(format!("public/{role}.cert.pem")))?;
        link("ca.key.pem", &dir.join(format!("private/{role}.key.pem")))?;
    }
    let gov = governance(opts.domains);
    write(&dir.join("enclaves/governance.xml"), gov.as_bytes())?;
    write(
        &dir.join("enclaves/governance.p7s"),
        &smime(&gov, &ca, &ca_key)?,
    )?;
    for (i, enclave) in opts.enclaves.iter().enumerate() {
        let rel = enclave.trim_start_matches('/');
        let e = dir.join("enclaves").join(rel);
        let up = "../".repeat(rel.split('/').count());
        let key = p256()?;
        let cert = certificate(enclave, &key, Some((&ca, &ca_key)), 2 + i as u32, opts.days)?;
        write(&e.join("key.pem"), &key.private_key_to_pem_pkcs8()?)?;
        write(&e.join("cert.pem"), &cert.to_pem()?)?;
        let perms = permissions(enclave, opts.domains, &cert);
        write(&e.join("permissions.xml"), perms.as_bytes())?;
        write(&e.join("permissions.p7s"), &smime(&perms, &ca, &ca_key)?)?;
        link(&format!("{up}governance.p7s"), &e.join("governance.p7s"))?;
        for role in ["identity_ca", "permissions_ca"] {
            link(
                &format!("{up}../public/{role}.cert.pem"),
                &e.join(format!("{role}.cert.pem")),
            )?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keystore_has_the_sros2_layout_and_verifies() {
        let tmp = tempfile::tempdir().unwrap();
        let ks = tmp.path().join("ks");
        let opts = KeystoreOptions {
            enclaves: vec!["/defnet".into(), "/robot/planner".into()],
            ..Default::default()
        };
        create_keystore(&ks, &opts).unwrap();
        let ca = X509::from_pem(&std::fs::read(ks.join("public/ca.cert.pem")).unwrap()).unwrap();
        for e in ["defnet", "robot/planner"] {
            let dir = ks.join("enclaves").join(e);
            crate::ros::security::check_enclave(&dir, crate::ros::security::now_unix()).unwrap();
            let cert = X509::from_pem(&std::fs::read(dir.join("cert.pem")).unwrap()).unwrap();
            assert!(cert.verify(&ca.public_key().unwrap()).unwrap(), "{e}");
            let p7 = std::fs::read(dir.join("permissions.p7s")).unwrap();
            let (p7, content) = Pkcs7::from_smime(&p7).unwrap();
            let mut store = openssl::x509::store::X509StoreBuilder::new().unwrap();
            store.add_cert(ca.clone()).unwrap();
            let mut out = Vec::new();
            p7.verify(
                &Stack::new().unwrap(),
                &store.build(),
                content.as_deref(),
                Some(&mut out),
                Pkcs7Flags::TEXT,
            )
            .unwrap();
            let text = String::from_utf8(out).unwrap();
            assert!(
                text.contains(&format!("<subject_name>CN=/{e}</subject_name>")),
                "{text}"
            );
            // The grant is valid exactly as long as the certificate (openssl's own rendering).
            let not_after = chrono::NaiveDateTime::parse_from_str(
                &cert.not_after().to_string(),
                "%b %e %H:%M:%S %Y GMT",
            )
            .unwrap()
            .format("<not_after>%Y-%m-%dT%H:%M:%S</not_after>")
            .to_string();
            assert!(text.contains(&not_after), "{not_after} in {text}");
        }
        assert!(matches!(
            create_keystore(&ks, &opts),
            Err(KeystoreError::Exists(_))
        ));
        for bad in ["defnet", "/", "/a/../b", "/a//b"] {
            let o = KeystoreOptions {
                enclaves: vec![bad.into()],
                ..Default::default()
            };
            assert!(matches!(
                create_keystore(&tmp.path().join(bad.replace('/', "_")), &o),
                Err(KeystoreError::EnclaveName(_))
            ));
        }
    }
}
