//! `host keys …`: the site operator's key management. `init` makes the host key and an
//! empty registry; `enrol` makes a box's key file and its part of the site (what `edge run`
//! reads) and adds its public key to the registry; `list`; `rotate` (new key, the old one
//! accepted for a grace period, so no report is lost while the box is updated); `revoke`
//! (a running host cuts the box off within a second: it re-reads the registry).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context};
use protocol::{DeviceId, SecretKey};
use site::keys::{write_private, BoxKeyFile, Enrolment, HostKeyFile, Registry};

/// Arguments of `host keys`.
#[derive(Debug, clap::Args)]
pub struct Args {
    #[command(subcommand)]
    command: KeysCommand,
}

#[derive(Debug, clap::Subcommand)]
enum KeysCommand {
    /// Create the host key and an empty registry at the paths of the site's [keys].
    Init {
        /// The site file.
        #[arg(long, value_name = "FILE")]
        config: PathBuf,
    },
    /// Enrol a box: write its key file and its part of the site into DIR, register its key.
    Enrol(DeviceArgs),
    /// Give a box a new key; its old key stays accepted for the grace period.
    Rotate {
        #[command(flatten)]
        device: DeviceArgs,
        /// How long the old key stays accepted, seconds.
        #[arg(long, default_value_t = 86_400)]
        grace_s: u64,
    },
    /// Revoke a box's key (takes effect on a running host within a second).
    Revoke {
        /// The site file.
        #[arg(long, value_name = "FILE")]
        config: PathBuf,
        /// The device id or name.
        #[arg(long, value_name = "ID|NAME")]
        device: String,
    },
    /// List the registry.
    List {
        /// The site file.
        #[arg(long, value_name = "FILE")]
        config: PathBuf,
    },
}

#[derive(Debug, clap::Args)]
struct DeviceArgs {
    /// The site file.
    #[arg(long, value_name = "FILE")]
    config: PathBuf,
    /// The device id or name.
    #[arg(long, value_name = "ID|NAME")]
    device: String,
    /// Where the box's files go (`box-<id>.key`, mode 0600, and `box-<id>.toml`).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
}

fn now_unix_s() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0)
}

struct Paths {
    host_key: PathBuf,
    registry: PathBuf,
}

fn paths(site: &site::SiteConfig) -> anyhow::Result<Paths> {
    match (&site.keys.host_key_file, &site.keys.registry_file) {
        (Some(h), Some(r)) => Ok(Paths {
            host_key: h.clone(),
            registry: r.clone(),
        }),
        _ => bail!(
            "{}: add a [keys] table naming both files, e.g.\n  [keys]\n  host_key_file = \
             \"keys/host.key\"\n  registry_file = \"keys/registry.toml\"",
            site.source.display()
        ),
    }
}

fn load(config: &Path) -> anyhow::Result<(site::SiteConfig, Paths)> {
    let site = site::SiteConfig::load(config)
        .with_context(|| format!("reading site file {}", config.display()))?;
    let p = paths(&site)?;
    Ok((site, p))
}

fn device_id(site: &site::SiteConfig, which: &str) -> anyhow::Result<DeviceId> {
    match which.parse::<DeviceId>() {
        Ok(id) => site.device(id),
        Err(_) => site.device_by_name(which),
    }
    .map(|d| d.id)
    .with_context(|| format!("device `{which}` is not in {}", site.source.display()))
}

/// Runs `host keys`.
pub fn run(args: Args) -> anyhow::Result<()> {
    match args.command {
        KeysCommand::Init { config } => init(&config),
        KeysCommand::Enrol(d) => enrol(&d, None),
        KeysCommand::Rotate { device, grace_s } => enrol(&device, Some(grace_s)),
        KeysCommand::Revoke { config, device } => revoke(&config, &device),
        KeysCommand::List { config } => list(&config),
    }
}

fn init(config: &Path) -> anyhow::Result<()> {
    let (_, p) = load(config)?;
    if p.host_key.exists() {
        bail!(
            "{} exists: refusing to replace the host key (every box would have to be \
             re-enrolled); delete it first if that is what you want",
            p.host_key.display()
        );
    }
    for dir in [p.host_key.parent(), p.registry.parent()]
        .into_iter()
        .flatten()
    {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let host = HostKeyFile {
        secret: SecretKey::generate(),
    };
    write_private(&p.host_key, &host.to_toml())
        .with_context(|| format!("writing {}", p.host_key.display()))?;
    if !p.registry.exists() {
        Registry::default()
            .save(&p.registry)
            .with_context(|| format!("writing {}", p.registry.display()))?;
    }
    println!(
        "host key {} (public {}), registry {}",
        p.host_key.display(),
        host.secret.public(),
        p.registry.display()
    );
    Ok(())
}

fn enrol(args: &DeviceArgs, rotate_grace_s: Option<u64>) -> anyhow::Result<()> {
    let (site, p) = load(&args.config)?;
    let device = device_id(&site, &args.device)?;
    let host = HostKeyFile::load(&p.host_key)?;
    let mut registry = Registry::load(&p.registry)?;
    let secret = SecretKey::generate();
    let public_key = secret.public();
    let now = now_unix_s();
    match (registry.entry_mut(device), rotate_grace_s) {
        (Some(_), None) => bail!(
            "device {device} is already enrolled: use `host keys rotate` to give it a new key"
        ),
        (None, Some(_)) => bail!("device {device} is not enrolled: use `host keys enrol`"),
        (Some(entry), Some(grace)) => {
            if entry.revoked {
                // A revoked key (a stolen box) never comes back, not even for a grace period.
                entry.previous_key = None;
                entry.previous_until_unix_s = None;
            } else {
                entry.previous_key = Some(entry.public_key);
                entry.previous_until_unix_s = Some(now.saturating_add(grace));
            }
            entry.public_key = public_key;
            entry.enrolled_unix_s = now;
            entry.revoked = false;
        }
        (None, None) => registry.boxes.push(Enrolment {
            device,
            public_key,
            previous_key: None,
            previous_until_unix_s: None,
            enrolled_unix_s: now,
            revoked: false,
        }),
    }
    std::fs::create_dir_all(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let key_path = args.out.join(format!("box-{device}.key"));
    let part_path = args.out.join(format!("box-{device}.toml"));
    let key_file = BoxKeyFile {
        device,
        secret,
        host_public_key: host.secret.public(),
    };
    write_private(&key_path, &key_file.to_toml())
        .with_context(|| format!("writing {}", key_path.display()))?;
    let part = site::box_part(&site, device)?;
    std::fs::write(&part_path, part).with_context(|| format!("writing {}", part_path.display()))?;
    // Registry last: a box whose files failed to write is not left enrolled.
    let check = Registry::from_str(&registry.to_toml(), &p.registry)?;
    check
        .save(&p.registry)
        .with_context(|| format!("writing {}", p.registry.display()))?;
    match rotate_grace_s {
        None => println!("enrolled device {device}: key {public_key}"),
        Some(g) => println!(
            "rotated device {device}: new key {public_key}; the old key is accepted for {g} s"
        ),
    }
    println!(
        "box files: {} (secret, mode 0600) and {}: install both on the box \
         (`edge run --config {} --key {}`)",
        key_path.display(),
        part_path.display(),
        part_path.display(),
        key_path.display()
    );
    Ok(())
}

fn revoke(config: &Path, which: &str) -> anyhow::Result<()> {
    let (site, p) = load(config)?;
    let device = device_id(&site, which)?;
    let mut registry = Registry::load(&p.registry)?;
    let Some(entry) = registry.entry_mut(device) else {
        bail!("device {device} is not enrolled");
    };
    entry.revoked = true;
    registry
        .save(&p.registry)
        .with_context(|| format!("writing {}", p.registry.display()))?;
    println!("revoked device {device}: a running host cuts it off within a second");
    Ok(())
}

fn list(config: &Path) -> anyhow::Result<()> {
    let (site, p) = load(config)?;
    let registry = Registry::load(&p.registry)?;
    let now = now_unix_s();
    println!("device  name                 key                       state");
    for b in &registry.boxes {
        let name = site
            .device(b.device)
            .map_or("(not in site)", |d| d.name.as_str());
        let state = if b.revoked {
            "revoked".to_string()
        } else {
            match b.previous_until_unix_s {
                Some(t) if t > now => format!("rotating: old key accepted {} s more", t - now),
                _ => "active".into(),
            }
        };
        println!("{:<7} {:<20} {:<25} {state}", b.device, name, b.public_key);
    }
    Ok(())
}
