//! DDS Security (SROS2) for the node's participant: which enclave of which keystore, as ROS 2
//! resolves it (`ROS_SECURITY_*` over the params), and the checks RustDDS does not make.
//!
//! Keystore layout (`ros2 security create_keystore` + `create_enclave`):
//! `<keystore>/enclaves/<enclave path>/` holds `identity_ca.cert.pem`, `cert.pem`, `key.pem`,
//! `permissions_ca.cert.pem`, `governance.p7s` and `permissions.p7s`.
//!
//! RustDDS 0.15.1 verifies the identity chain and the signatures, but not certificate validity
//! dates: an expired certificate is refused here, at start, for the node's own enclave only.

use crate::pipeline::params::SecurityParams;
use std::path::{Path, PathBuf};

/// The files of an enclave, in RustDDS's (and rmw_dds_common's) default names.
pub const ENCLAVE_FILES: [&str; 6] = [
    "identity_ca.cert.pem",
    "cert.pem",
    "key.pem",
    "permissions_ca.cert.pem",
    "governance.p7s",
    "permissions.p7s",
];

/// Why the node cannot start secured.
#[derive(Debug, thiserror::Error)]
pub enum SecurityError {
    #[error(
        "security is enabled but no keystore is set (security.keystore or ROS_SECURITY_KEYSTORE)"
    )]
    NoKeystore,
    #[error("missing security file {0}")]
    Missing(PathBuf),
    #[error("reading security file {path}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is not a PEM certificate")]
    NotACertificate {
        path: PathBuf,
        #[source]
        source: openssl::error::ErrorStack,
    },
    #[error("certificate {path} is not valid now (valid from {not_before} to {not_after})")]
    Expired {
        path: PathBuf,
        not_before: String,
        not_after: String,
    },
    #[error("ROS_SECURITY_STRATEGY={0}: expected Enforce or Permissive")]
    Strategy(String),
}

/// What the participant runs with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Security {
    /// No DDS Security: anything on the domain (within the discovery range) can talk to it.
    Off,
    /// Authenticated, access-controlled and encrypted with the enclave in this folder.
    Enclave(PathBuf),
}

/// The environment variables ROS 2 reads, as given (None: unset).
#[derive(Debug, Clone, Default)]
pub struct SecurityEnv {
    pub enable: Option<String>,
    pub keystore: Option<String>,
    pub enclave_override: Option<String>,
    pub strategy: Option<String>,
}

impl SecurityEnv {
    /// This process's `ROS_SECURITY_ENABLE`, `ROS_SECURITY_KEYSTORE`,
    /// `ROS_SECURITY_ENCLAVE_OVERRIDE` and `ROS_SECURITY_STRATEGY`.
    pub fn from_process() -> Self {
        let var = |k: &str| std::env::var(k).ok().filter(|v| !v.is_empty());
        SecurityEnv {
            enable: var("ROS_SECURITY_ENABLE"),
            keystore: var("ROS_SECURITY_KEYSTORE"),
            enclave_override: var("ROS_SECURITY_ENCLAVE_OVERRIDE"),
            strategy: var("ROS_SECURITY_STRATEGY"),
        }
    }
}

/// The enclave folder of `enclave` (`/defnet`, `/robot/defnet`) in `keystore`.
pub fn enclave_dir(keystore: &Path, enclave: &str) -> PathBuf {
    keystore
        .join("enclaves")
        .join(enclave.trim_start_matches('/'))
}

/// Resolves `p` and `env` as ROS 2 does: the environment over the params; with security on,
/// `Enforce` (the default here, unlike ROS 2's Permissive) refuses to start without a usable
/// enclave, `Permissive` falls back to no security with a warning.
pub fn resolve(p: &SecurityParams, env: &SecurityEnv) -> Result<Security, SecurityError> {
    let enabled = match env.enable.as_deref() {
        Some(v) => v.eq_ignore_ascii_case("true"),
        None => p.enabled,
    };
    if !enabled {
        return Ok(Security::Off);
    }
    let enforce = match env.strategy.as_deref() {
        None => true,
        Some(s) if s.eq_ignore_ascii_case("enforce") => true,
        Some(s) if s.eq_ignore_ascii_case("permissive") => false,
        Some(s) => return Err(SecurityError::Strategy(s.to_string())),
    };
    let checked = (|| {
        let keystore = env
            .keystore
            .as_ref()
            .map(PathBuf::from)
            .or_else(|| p.keystore.clone())
            .ok_or(SecurityError::NoKeystore)?;
        let enclave = env.enclave_override.as_deref().unwrap_or(&p.enclave);
        let dir = enclave_dir(&keystore, enclave);
        check_enclave(&dir, now_unix())?;
        Ok(dir)
    })();
    match checked {
        Ok(dir) => Ok(Security::Enclave(dir)),
        Err(e) if !enforce => {
            tracing::warn!("DDS security off (ROS_SECURITY_STRATEGY=Permissive): {e}");
            Ok(Security::Off)
        }
        Err(e) => Err(e),
    }
}

/// Now, Unix seconds.
pub(crate) fn now_unix() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs() as i64)
}

/// Every file of the enclave is there, and its certificates are valid at `now` (Unix
/// seconds).
pub fn check_enclave(dir: &Path, now: i64) -> Result<(), SecurityError> {
    for f in ENCLAVE_FILES {
        let path = dir.join(f);
        if !path.is_file() {
            return Err(SecurityError::Missing(path));
        }
    }
    for f in [
        "identity_ca.cert.pem",
        "cert.pem",
        "permissions_ca.cert.pem",
    ] {
        check_validity(&dir.join(f), now)?;
    }
    Ok(())
}

/// The certificate at `path` is valid at `now` (Unix seconds).
pub fn check_validity(path: &Path, now: i64) -> Result<(), SecurityError> {
    let pem = std::fs::read(path).map_err(|source| SecurityError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    let cert =
        openssl::x509::X509::from_pem(&pem).map_err(|source| SecurityError::NotACertificate {
            path: path.to_path_buf(),
            source,
        })?;
    let at = openssl::asn1::Asn1Time::from_unix(now).map_err(|source| {
        SecurityError::NotACertificate {
            path: path.to_path_buf(),
            source,
        }
    })?;
    if cert.not_before() > at || cert.not_after() < at {
        return Err(SecurityError::Expired {
            path: path.to_path_buf(),
            not_before: cert.not_before().to_string(),
            not_after: cert.not_after().to_string(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(enabled: bool, keystore: Option<&Path>) -> SecurityParams {
        SecurityParams {
            enabled,
            keystore: keystore.map(Path::to_path_buf),
            ..Default::default()
        }
    }

    fn keystore(dir: &Path, enclaves: &[&str]) -> PathBuf {
        let ks = dir.join("ks");
        let opts = crate::ros::keystore::KeystoreOptions {
            enclaves: enclaves.iter().map(|e| e.to_string()).collect(),
            ..Default::default()
        };
        crate::ros::keystore::create_keystore(&ks, &opts).unwrap();
        ks
    }

    #[test]
    fn the_environment_overrides_the_params_as_in_ros2() {
        let tmp = tempfile::tempdir().unwrap();
        let ks = keystore(tmp.path(), &["/defnet", "/robot/defnet"]);
        let none = SecurityEnv::default();
        assert_eq!(
            resolve(&params(false, Some(&ks)), &none).unwrap(),
            Security::Off
        );
        assert_eq!(
            resolve(&params(true, Some(&ks)), &none).unwrap(),
            Security::Enclave(ks.join("enclaves/defnet"))
        );
        let env = SecurityEnv {
            enable: Some("true".into()),
            keystore: Some(ks.display().to_string()),
            enclave_override: Some("/robot/defnet".into()),
            strategy: None,
        };
        assert_eq!(
            resolve(&params(false, None), &env).unwrap(),
            Security::Enclave(ks.join("enclaves/robot/defnet"))
        );
        let off = SecurityEnv {
            enable: Some("false".into()),
            ..Default::default()
        };
        assert_eq!(
            resolve(&params(true, Some(&ks)), &off).unwrap(),
            Security::Off
        );
    }

    #[test]
    fn enforce_refuses_and_permissive_falls_back() {
        let tmp = tempfile::tempdir().unwrap();
        let ks = keystore(tmp.path(), &["/defnet"]);
        let none = SecurityEnv::default();
        assert!(matches!(
            resolve(&params(true, None), &none),
            Err(SecurityError::NoKeystore)
        ));
        let wrong = SecurityEnv {
            enclave_override: Some("/nobody".into()),
            ..Default::default()
        };
        match resolve(&params(true, Some(&ks)), &wrong) {
            Err(SecurityError::Missing(p)) => {
                assert!(p.ends_with("enclaves/nobody/identity_ca.cert.pem"), "{p:?}")
            }
            other => panic!("{other:?}"),
        }
        let permissive = SecurityEnv {
            strategy: Some("Permissive".into()),
            ..wrong.clone()
        };
        assert_eq!(
            resolve(&params(true, Some(&ks)), &permissive).unwrap(),
            Security::Off
        );
        let typo = SecurityEnv {
            strategy: Some("enforcing".into()),
            ..Default::default()
        };
        assert!(matches!(
            resolve(&params(true, Some(&ks)), &typo),
            Err(SecurityError::Strategy(_))
        ));
    }

    #[test]
    fn certificates_are_checked_against_the_clock() {
        let tmp = tempfile::tempdir().unwrap();
        let ks = keystore(tmp.path(), &["/defnet"]);
        let dir = enclave_dir(&ks, "/defnet");
        let now = now_unix();
        check_enclave(&dir, now).unwrap();
        assert!(matches!(
            check_enclave(&dir, now + 3651 * 86_400),
            Err(SecurityError::Expired { .. })
        ));
        assert!(matches!(
            check_enclave(&dir, now - 86_400),
            Err(SecurityError::Expired { .. })
        ));
        std::fs::write(dir.join("cert.pem"), b"not a certificate").unwrap();
        match check_enclave(&dir, now) {
            Err(SecurityError::NotACertificate { path, .. }) => assert!(path.ends_with("cert.pem")),
            other => panic!("{other:?}"),
        }
    }
}
