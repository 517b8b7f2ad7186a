//! `host tokens add|list|remove` (dashboard access tokens: the secret is printed once, only
//! its argon2id hash is stored) and `host tls self-signed` (a certificate for a first install).
//! The files default to the ones `[host.dashboard]` of `--config` names.

use crate::dashboard::{auth, tls};
use anyhow::Context;
use std::path::{Path, PathBuf};

/// Arguments of `host tokens`.
#[derive(Debug, clap::Args)]
pub struct TokensArgs {
    #[command(subcommand)]
    command: TokensCommand,
}

/// Where the tokens file is: `--file`, or `[host.dashboard] tokens_file` of `--config`.
#[derive(Debug, Clone, clap::Args)]
pub struct TokensFile {
    /// The tokens file.
    #[arg(long, conflicts_with = "config")]
    pub file: Option<PathBuf>,
    /// The site file whose `[host.dashboard] tokens_file` to use.
    #[arg(long)]
    pub config: Option<PathBuf>,
}

#[derive(Debug, clap::Subcommand)]
enum TokensCommand {
    /// Creates a token, stores its hash and prints the token once.
    Add {
        #[command(flatten)]
        file: TokensFile,
        /// `viewer` (every read route: the office screen, Prometheus) or `admin`
        /// (also /api/admin/*).
        #[arg(long)]
        role: String,
        /// Who or what holds the token, e.g. `office-screen` (no spaces).
        #[arg(long)]
        name: String,
    },
    /// Lists the tokens (id, role, name; never a secret).
    List {
        #[command(flatten)]
        file: TokensFile,
    },
    /// Removes a token by id (a running host refuses it, and ends its sessions, within 5 s).
    Remove {
        #[command(flatten)]
        file: TokensFile,
        /// The id (8 hex digits, the part after `sv1.`).
        #[arg(long)]
        id: String,
    },
}

/// Arguments of `host tls`.
#[derive(Debug, clap::Args)]
pub struct TlsArgs {
    #[command(subcommand)]
    command: TlsCommand,
}

#[derive(Debug, clap::Subcommand)]
enum TlsCommand {
    /// Writes a self-signed certificate and its key (PEM; the key readable by its owner only).
    SelfSigned {
        /// Certificate file to write.
        #[arg(long)]
        cert: PathBuf,
        /// Key file to write.
        #[arg(long)]
        key: PathBuf,
        /// DNS names or IP addresses the office screen uses to reach the host (repeatable).
        #[arg(long = "name", required = true)]
        names: Vec<String>,
        /// Overwrite existing files.
        #[arg(long)]
        force: bool,
    },
}

fn tokens_path(f: &TokensFile) -> anyhow::Result<PathBuf> {
    if let Some(p) = &f.file {
        return Ok(p.clone());
    }
    let Some(config) = &f.config else {
        anyhow::bail!(
            "give --file TOKENS or --config site.toml (with [host.dashboard] tokens_file)"
        );
    };
    let site = site::SiteConfig::load(config)
        .with_context(|| format!("loading site file {}", config.display()))?;
    let Some(t) = &site.host.dashboard.tokens_file else {
        anyhow::bail!(
            "{}: [host.dashboard] tokens_file is not set (give --file, or set it)",
            config.display()
        );
    };
    let base = config.parent().unwrap_or(Path::new("."));
    Ok(if t.is_absolute() {
        t.clone()
    } else {
        base.join(t)
    })
}

fn read_or_empty(path: &Path) -> anyhow::Result<Vec<auth::TokenEntry>> {
    if path.exists() {
        Ok(auth::read_tokens(path)?)
    } else {
        Ok(Vec::new())
    }
}

/// Runs `host tokens …`.
pub fn run_tokens(args: TokensArgs) -> anyhow::Result<()> {
    match args.command {
        TokensCommand::Add { file, role, name } => {
            let path = tokens_path(&file)?;
            let role: auth::Role = role.parse()?;
            let mut entries = read_or_empty(&path)?;
            let (entry, token) = loop {
                let (e, t) = auth::new_token(&name, role)?;
                if !entries.iter().any(|o| o.id == e.id) {
                    break (e, t);
                }
            };
            let id = entry.id.clone();
            entries.push(entry);
            auth::write_tokens(&path, &entries)?;
            eprintln!(
                "host: token {id} ({role}, {name}) added to {}; a running host applies it within \
                 5 s. The token is shown once, only its hash is stored:",
                path.display()
            );
            println!("{token}");
        }
        TokensCommand::List { file } => {
            let path = tokens_path(&file)?;
            for e in auth::read_tokens(&path)? {
                println!("{} {} {}", e.id, e.role, e.name);
            }
        }
        TokensCommand::Remove { file, id } => {
            let path = tokens_path(&file)?;
            let mut entries = auth::read_tokens(&path)?;
            let before = entries.len();
            entries.retain(|e| e.id != id);
            if entries.len() == before {
                anyhow::bail!("{}: no token with id {id}", path.display());
            }
            auth::write_tokens(&path, &entries)?;
            println!(
                "host: token {id} removed from {}; a running host refuses it within 5 s",
                path.display()
            );
        }
    }
    Ok(())
}

/// Runs `host tls …`.
pub fn run_tls(args: TlsArgs) -> anyhow::Result<()> {
    match args.command {
        TlsCommand::SelfSigned {
            cert,
            key,
            names,
            force,
        } => {
            for p in [&cert, &key] {
                if p.exists() && !force {
                    anyhow::bail!("{} exists (give --force to overwrite)", p.display());
                }
            }
            let (cert_pem, key_pem) = tls::self_signed(&names)?;
            tls::write_pem(&key, &key_pem, true)?;
            tls::write_pem(&cert, &cert_pem, false)?;
            println!(
                "host: self-signed certificate for {} in {} (key {}); browsers will ask to trust it once",
                names.join(", "),
                cert.display(),
                key.display()
            );
        }
    }
    Ok(())
}
