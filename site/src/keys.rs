//! Key files and the device registry (protocol 3: one static key per box, see
//! `protocol::noise`). Nothing secret is in the site file:
//!
//! - `[keys]` in the site file names the host's key file and the registry;
//! - the **host key file** (`secret_key = "<64 hex>"`, mode 0600) is read by the host only;
//! - the **registry** (public keys only, written by `host keys`) maps box keys to devices,
//!   with a rotation's previous key and its grace deadline, and revocations;
//! - a **box key file** (`device`, `secret_key`, `host_public_key`, mode 0600) is all a box
//!   holds.
//!
//! Duplicate, all-zero, small-order and documentation example keys are refused at load with
//! the file and the field named.

use std::collections::HashMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use protocol::{DeviceId, PublicKey, SecretKey};
use serde::Deserialize;

use crate::{parse_toml, SiteError};

/// `[keys]` of the site file (paths resolved against the site file's folder).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct KeysConfig {
    /// The host's key file.
    pub host_key_file: Option<PathBuf>,
    /// The device registry.
    pub registry_file: Option<PathBuf>,
}

#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawKeys {
    host_key_file: Option<PathBuf>,
    registry_file: Option<PathBuf>,
}

impl RawKeys {
    pub(crate) fn resolve(self, base: &Path) -> KeysConfig {
        KeysConfig {
            host_key_file: self.host_key_file.map(|p| base.join(p)),
            registry_file: self.registry_file.map(|p| base.join(p)),
        }
    }
}

/// One enrolled box in the registry.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Enrolment {
    /// The device id the key is enrolled for.
    pub device: DeviceId,
    /// The box's current public key.
    pub public_key: PublicKey,
    /// During a rotation: the key being replaced, accepted until `previous_until_unix_s`.
    pub previous_key: Option<PublicKey>,
    /// End of the rotation's grace period, Unix seconds.
    pub previous_until_unix_s: Option<u64>,
    /// When the current key was enrolled, Unix seconds.
    pub enrolled_unix_s: u64,
    /// A revoked box is refused, and cut off if connected.
    pub revoked: bool,
}

/// The device registry: which box key belongs to which device.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Registry {
    /// Entries in file order, one per device.
    pub boxes: Vec<Enrolment>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawRegistry {
    #[serde(default)]
    boxes: Vec<RawEnrolment>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawEnrolment {
    device: DeviceId,
    public_key: String,
    previous_key: Option<String>,
    previous_until_unix_s: Option<u64>,
    #[serde(default)]
    enrolled_unix_s: u64,
    #[serde(default)]
    revoked: bool,
}

fn read(path: &Path) -> Result<String, SiteError> {
    std::fs::read_to_string(path).map_err(|source| SiteError::Read {
        path: path.to_path_buf(),
        source,
    })
}

fn invalid(path: &Path, field: impl Into<String>, message: impl Into<String>) -> SiteError {
    SiteError::Invalid {
        path: path.to_path_buf(),
        field: field.into(),
        message: message.into(),
    }
}

fn public(path: &Path, field: &str, hex: &str) -> Result<PublicKey, SiteError> {
    let key = PublicKey::from_hex(hex).map_err(|e| invalid(path, field, e.to_string()))?;
    key.check()
        .map_err(|e| invalid(path, field, e.to_string()))?;
    Ok(key)
}

fn secret(path: &Path, field: &str, hex: &str) -> Result<SecretKey, SiteError> {
    let key = SecretKey::from_hex(hex).map_err(|e| invalid(path, field, e.to_string()))?;
    key.check()
        .map_err(|e| invalid(path, field, e.to_string()))?;
    key.public()
        .check()
        .map_err(|e| invalid(path, field, e.to_string()))?;
    Ok(key)
}

/// Reads a secret file: opened once without following a symlink, its mode checked on the
/// open file (no window between check and read), refused when group or others may read it
/// (like ssh does).
fn read_private(path: &Path) -> Result<String, SiteError> {
    use std::io::Read;
    let read_err = |source| SiteError::Read {
        path: path.to_path_buf(),
        source,
    };
    let mut options = std::fs::OpenOptions::new();
    options.read(true);
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt;
        options.custom_flags(libc::O_NOFOLLOW);
    }
    let mut file = options.open(path).map_err(read_err)?;
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = file.metadata().map_err(read_err)?.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(invalid(
                path,
                ".",
                format!("a key file must be readable by its owner only (mode {mode:o}): chmod 600"),
            ));
        }
    }
    let mut text = String::new();
    file.read_to_string(&mut text).map_err(read_err)?;
    Ok(text)
}

/// A fresh temporary file next to `path` (random name, created new: never an existing file
/// or a planted symlink), mode `mode`.
fn create_temp(path: &Path, mode: u32) -> std::io::Result<(PathBuf, std::fs::File)> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("key");
    for _ in 0..16 {
        let tag: u64 = rand::random();
        let tmp = dir.join(format!(".{name}.{tag:016x}.tmp"));
        let mut options = std::fs::OpenOptions::new();
        options.write(true).create_new(true);
        #[cfg(unix)]
        {
            use std::os::unix::fs::OpenOptionsExt;
            options.mode(mode);
        }
        #[cfg(not(unix))]
        let _ = mode;
        match options.open(&tmp) {
            Ok(f) => return Ok((tmp, f)),
            Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e),
        }
    }
    Err(std::io::Error::other("no free temporary file name"))
}

/// Writes `text` to `path` atomically with mode `mode`: a fresh temporary file, fsync,
/// rename, fsync of the folder, so a crash never leaves half a file and nobody else ever
/// holds the bytes.
fn write_atomic(path: &Path, text: &str, mode: u32) -> std::io::Result<()> {
    use std::io::Write;
    let (tmp, mut f) = create_temp(path, mode)?;
    let result = f
        .write_all(text.as_bytes())
        .and_then(|()| f.sync_all())
        .and_then(|()| std::fs::rename(&tmp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result?;
    if let Some(dir) = path.parent() {
        if let Ok(d) = std::fs::File::open(if dir.as_os_str().is_empty() {
            Path::new(".")
        } else {
            dir
        }) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Writes a secret `text` to `path` with mode 0600 (see `write_atomic`).
pub fn write_private(path: &Path, text: &str) -> std::io::Result<()> {
    write_atomic(path, text, 0o600)
}

impl Registry {
    /// Reads and checks a registry file.
    pub fn load(path: &Path) -> Result<Self, SiteError> {
        Self::from_str(&read(path)?, path)
    }

    /// Parses and checks registry TOML (`path` names it in errors).
    #[allow(clippy::should_implement_trait)]
    pub fn from_str(text: &str, path: &Path) -> Result<Self, SiteError> {
        let raw: RawRegistry = parse_toml(text, path)?;
        let mut boxes = Vec::with_capacity(raw.boxes.len());
        let mut seen_keys: HashMap<PublicKey, String> = HashMap::new();
        let mut seen_devices: HashMap<DeviceId, usize> = HashMap::new();
        for (i, b) in raw.boxes.into_iter().enumerate() {
            let field = format!("boxes[{i}]");
            if let Some(first) = seen_devices.insert(b.device, i) {
                return Err(invalid(
                    path,
                    format!("{field}.device"),
                    format!(
                        "device {} is enrolled twice (also boxes[{first}])",
                        b.device
                    ),
                ));
            }
            let public_key = public(path, &format!("{field}.public_key"), &b.public_key)?;
            let previous_key = b
                .previous_key
                .as_deref()
                .map(|k| public(path, &format!("{field}.previous_key"), k))
                .transpose()?;
            for (name, key) in [
                ("public_key", Some(public_key)),
                ("previous_key", previous_key),
            ] {
                let Some(key) = key else { continue };
                let here = format!("{field}.{name}");
                if let Some(other) = seen_keys.insert(key, here.clone()) {
                    return Err(invalid(
                        path,
                        here,
                        format!("the same key is also at {other}: every box needs its own key"),
                    ));
                }
            }
            if previous_key.is_some() != b.previous_until_unix_s.is_some() {
                return Err(invalid(
                    path,
                    format!("{field}.previous_until_unix_s"),
                    "previous_key and previous_until_unix_s go together",
                ));
            }
            boxes.push(Enrolment {
                device: b.device,
                public_key,
                previous_key,
                previous_until_unix_s: b.previous_until_unix_s,
                enrolled_unix_s: b.enrolled_unix_s,
                revoked: b.revoked,
            });
        }
        Ok(Self { boxes })
    }

    /// The device `key` is accepted for at `now_unix_s`: its current key, or the previous one
    /// before the grace deadline; never a revoked box.
    pub fn accepted(&self, key: &PublicKey, now_unix_s: u64) -> Option<DeviceId> {
        self.boxes.iter().find_map(|b| {
            if b.revoked {
                return None;
            }
            let current = b.public_key == *key;
            let previous = b.previous_key == Some(*key)
                && b.previous_until_unix_s.is_some_and(|t| now_unix_s < t);
            (current || previous).then_some(b.device)
        })
    }

    /// The entry of `device`.
    pub fn entry(&self, device: DeviceId) -> Option<&Enrolment> {
        self.boxes.iter().find(|b| b.device == device)
    }

    /// The entry of `device`, mutable.
    pub fn entry_mut(&mut self, device: DeviceId) -> Option<&mut Enrolment> {
        self.boxes.iter_mut().find(|b| b.device == device)
    }

    /// The registry as TOML (what [`Registry::from_str`] reads back).
    pub fn to_toml(&self) -> String {
        let mut out = String::from(
            "# Device registry of the host: box public keys (no secrets). Written by `host keys`.\n",
        );
        for b in &self.boxes {
            let _ = writeln!(out, "\n[[boxes]]\ndevice = {}", b.device);
            let _ = writeln!(out, "public_key = \"{}\"", b.public_key.to_hex());
            let _ = writeln!(out, "enrolled_unix_s = {}", b.enrolled_unix_s);
            if let (Some(k), Some(t)) = (b.previous_key, b.previous_until_unix_s) {
                let _ = writeln!(out, "previous_key = \"{}\"", k.to_hex());
                let _ = writeln!(out, "previous_until_unix_s = {t}");
            }
            if b.revoked {
                let _ = writeln!(out, "revoked = true");
            }
        }
        out
    }

    /// Writes the registry atomically, mode 0640 (a fresh temporary file, fsync, rename:
    /// the host polling it never reads half a file, a crash never leaves an empty one).
    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        write_atomic(path, &self.to_toml(), 0o640)
    }
}

/// The host's key file.
#[derive(Debug, Clone)]
pub struct HostKeyFile {
    /// The host's static secret.
    pub secret: SecretKey,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawHostKey {
    secret_key: String,
}

impl HostKeyFile {
    /// Reads a host key file (must be mode 0600).
    pub fn load(path: &Path) -> Result<Self, SiteError> {
        let raw: RawHostKey = parse_toml(&read_private(path)?, path)?;
        Ok(Self {
            secret: secret(path, "secret_key", &raw.secret_key)?,
        })
    }

    /// The file's text.
    pub fn to_toml(&self) -> String {
        format!(
            "# Site Vision host key: SECRET, keep mode 0600. Public key: {}\nsecret_key = \"{}\"\n",
            self.secret.public().to_hex(),
            self.secret.to_hex()
        )
    }
}

/// What a box holds: its key file.
#[derive(Debug, Clone)]
pub struct BoxKeyFile {
    /// The device this key is for.
    pub device: DeviceId,
    /// The box's static secret.
    pub secret: SecretKey,
    /// The host's public key.
    pub host_public_key: PublicKey,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawBoxKey {
    device: DeviceId,
    secret_key: String,
    host_public_key: String,
}

impl BoxKeyFile {
    /// Reads a box key file (must be mode 0600).
    pub fn load(path: &Path) -> Result<Self, SiteError> {
        let raw: RawBoxKey = parse_toml(&read_private(path)?, path)?;
        let secret = secret(path, "secret_key", &raw.secret_key)?;
        let host_public_key = public(path, "host_public_key", &raw.host_public_key)?;
        if host_public_key == secret.public() {
            return Err(invalid(
                path,
                "host_public_key",
                "the host's key equals this box's own key",
            ));
        }
        Ok(Self {
            device: raw.device,
            secret,
            host_public_key,
        })
    }

    /// The file's text.
    pub fn to_toml(&self) -> String {
        format!(
            "# Site Vision box key of device {}: SECRET, keep mode 0600.\n\
             # Public key (in the host's registry): {}\n\
             device = {}\nsecret_key = \"{}\"\nhost_public_key = \"{}\"\n",
            self.device,
            self.secret.public().to_hex(),
            self.device,
            self.secret.to_hex(),
            self.host_public_key.to_hex()
        )
    }

    /// The session keys the edge runtime uses.
    pub fn box_keys(&self) -> protocol::session::BoxKeys {
        protocol::session::BoxKeys {
            secret: self.secret.clone(),
            host: self.host_public_key,
        }
    }
}

fn derive(seed: u64, label: &[u8], index: u64) -> SecretKey {
    use sha2::Digest;
    let mut h = sha2::Sha256::new();
    h.update(b"site-vision derived key/");
    h.update(label);
    h.update(seed.to_le_bytes());
    h.update(index.to_le_bytes());
    SecretKey::from_bytes(h.finalize().into())
}

/// A box secret derived from `seed` (the simulator, tests and benches: never a real box,
/// whose key `host keys enrol` draws from the OS).
pub fn derived_box_secret(seed: u64, device: DeviceId) -> SecretKey {
    derive(seed, b"box", u64::from(device))
}

/// The host secret derived from `seed` (simulator, tests, benches).
pub fn derived_host_secret(seed: u64) -> SecretKey {
    derive(seed, b"host", 0)
}

/// What box `device` holds under `seed`.
pub fn derived_box_keys(seed: u64, device: DeviceId) -> protocol::session::BoxKeys {
    protocol::session::BoxKeys {
        secret: derived_box_secret(seed, device),
        host: derived_host_secret(seed).public(),
    }
}

/// The host's keys with every one of `devices` enrolled under its derived key (a fixed
/// registry: tests and benches that run a bare `host_handshake`).
pub fn derived_host_keys(
    seed: u64,
    devices: impl IntoIterator<Item = DeviceId>,
) -> protocol::session::HostKeys {
    let registry: HashMap<PublicKey, DeviceId> = devices
        .into_iter()
        .map(|d| (derived_box_secret(seed, d).public(), d))
        .collect();
    protocol::session::HostKeys {
        secret: derived_host_secret(seed),
        registry: std::sync::Arc::new(registry),
    }
}

/// The key file of box `device` under `seed`, written to `path` (mode 0600).
pub fn write_derived_box_key(seed: u64, device: DeviceId, path: &Path) -> std::io::Result<()> {
    let file = BoxKeyFile {
        device,
        secret: derived_box_secret(seed, device),
        host_public_key: derived_host_secret(seed).public(),
    };
    write_private(path, &file.to_toml())
}

/// A registry with every one of `devices` enrolled under its derived key.
pub fn derived_registry(seed: u64, devices: impl IntoIterator<Item = DeviceId>) -> Registry {
    Registry {
        boxes: devices
            .into_iter()
            .map(|device| Enrolment {
                device,
                public_key: derived_box_secret(seed, device).public(),
                previous_key: None,
                previous_until_unix_s: None,
                enrolled_unix_s: 0,
                revoked: false,
            })
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(byte: u8) -> PublicKey {
        SecretKey::from_bytes([byte; 32]).public()
    }

    #[test]
    fn registry_round_trips_and_answers_by_time() {
        let reg = Registry {
            boxes: vec![
                Enrolment {
                    device: 1,
                    public_key: key(1),
                    previous_key: Some(key(9)),
                    previous_until_unix_s: Some(1000),
                    enrolled_unix_s: 500,
                    revoked: false,
                },
                Enrolment {
                    device: 2,
                    public_key: key(2),
                    previous_key: None,
                    previous_until_unix_s: None,
                    enrolled_unix_s: 0,
                    revoked: true,
                },
            ],
        };
        let back = Registry::from_str(&reg.to_toml(), Path::new("r.toml")).unwrap();
        assert_eq!(back, reg);
        assert_eq!(back.accepted(&key(1), 2000), Some(1));
        assert_eq!(back.accepted(&key(9), 999), Some(1));
        assert_eq!(back.accepted(&key(9), 1000), None, "grace over");
        assert_eq!(back.accepted(&key(2), 0), None, "revoked");
        assert_eq!(back.accepted(&key(3), 0), None);
    }

    #[test]
    fn duplicate_zero_and_example_keys_are_refused_with_the_field() {
        let k1 = key(1).to_hex();
        let dup = format!(
            "[[boxes]]\ndevice = 1\npublic_key = \"{k1}\"\n[[boxes]]\ndevice = 2\npublic_key = \"{k1}\"\n"
        );
        let e = Registry::from_str(&dup, Path::new("reg.toml")).unwrap_err();
        assert_eq!(e.field(), Some("boxes[1].public_key"), "{e}");
        assert!(e.to_string().contains("reg.toml"), "{e}");
        let zero = format!(
            "[[boxes]]\ndevice = 1\npublic_key = \"{}\"\n",
            "0".repeat(64)
        );
        let e = Registry::from_str(&zero, Path::new("reg.toml")).unwrap_err();
        assert!(e.to_string().contains("all zero"), "{e}");
        let example = format!(
            "[[boxes]]\ndevice = 1\npublic_key = \"{}\"\n",
            protocol::noise::EXAMPLE_PUBLIC_KEYS[0]
        );
        let e = Registry::from_str(&example, Path::new("reg.toml")).unwrap_err();
        assert!(e.to_string().contains("example"), "{e}");
        let twice = format!(
            "[[boxes]]\ndevice = 1\npublic_key = \"{k1}\"\n[[boxes]]\ndevice = 1\npublic_key = \"{}\"\n",
            key(2).to_hex()
        );
        let e = Registry::from_str(&twice, Path::new("reg.toml")).unwrap_err();
        assert_eq!(e.field(), Some("boxes[1].device"), "{e}");
    }

    #[test]
    fn key_files_are_private_and_round_trip() {
        let dir = std::env::temp_dir().join(format!("site-keys-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut b = [4u8; 32];
        b[0] = 5;
        let file = BoxKeyFile {
            device: 4,
            secret: SecretKey::from_bytes(b),
            host_public_key: key(1),
        };
        let path = dir.join("box.key");
        write_private(&path, &file.to_toml()).unwrap();
        let back = BoxKeyFile::load(&path).unwrap();
        assert_eq!(back.device, 4);
        assert_eq!(back.secret, file.secret);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
            let e = BoxKeyFile::load(&path).unwrap_err();
            assert!(e.to_string().contains("chmod 600"), "{e}");
        }
        let host = HostKeyFile {
            secret: derived_host_secret(3),
        };
        // A secret anyone could guess is refused with the field.
        let weak = HostKeyFile {
            secret: SecretKey::from_bytes([0; 32]),
        };
        let wp = dir.join("weak.key");
        write_private(&wp, &weak.to_toml()).unwrap();
        let e = HostKeyFile::load(&wp).unwrap_err();
        assert_eq!(e.field(), Some("secret_key"), "{e}");
        // A symlink to a key file is not followed.
        #[cfg(unix)]
        {
            let link = dir.join("link.key");
            std::os::unix::fs::symlink(&wp, &link).unwrap();
            assert!(matches!(
                HostKeyFile::load(&link),
                Err(SiteError::Read { .. })
            ));
        }
        let hp = dir.join("host.key");
        write_private(&hp, &host.to_toml()).unwrap();
        assert_eq!(HostKeyFile::load(&hp).unwrap().secret, host.secret);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
