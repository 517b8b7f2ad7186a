//! Who may read the dashboard and API, and who may change things: access tokens with a role
//! (`viewer`: every read route; `admin`: also `/api/admin/*`), stored only as argon2id hashes
//! in a tokens file, presented as `Authorization: Bearer <token>` or exchanged at `/login` for
//! a session cookie (HttpOnly, Secure, SameSite=Strict).
//!
//! A token is `sv1.<id>.<secret>`: the id (8 hex digits, public) picks the one file line to
//! verify, so a request costs one argon2 verification at most; a verified token is cached as
//! the SHA-256 of the token, compared in constant time, so later requests cost a hash. A live
//! session or a cached token is accepted before any limit applies (an attacker behind the
//! same NAT cannot lock the office screen out). Every other attempt (one that would reach
//! argon2, or names an unknown id) is counted per source address (IPv6 per /64) *before* it
//! is verified and refunded when it succeeds, so parallel guesses cannot overrun the limit;
//! past it the answer is 429. At most [`MAX_CONCURRENT_VERIFY`] argon2 verification runs at
//! once (19 MiB); a further one is answered 503 at once instead of queueing.
//!
//! The tokens file fails closed: when it becomes unreadable, is deleted, fails to parse or is
//! readable by group/others, no token is accepted until it is fixed (logged as an error).

use argon2::password_hash::{PasswordHash, PasswordHasher, PasswordVerifier, SaltString};
use argon2::{Algorithm, Argon2, Params, Version};
use rand::RngCore;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::net::IpAddr;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Argon2id memory cost, KiB (OWASP's first recommended set: m = 19 MiB, t = 2, p = 1).
pub const ARGON2_M_KIB: u32 = 19 * 1024;
/// Argon2id passes.
pub const ARGON2_T: u32 = 2;
/// Argon2id lanes.
pub const ARGON2_P: u32 = 1;
/// Argon2 verifications running at once at most (each holds `ARGON2_M_KIB` of memory).
pub const MAX_CONCURRENT_VERIFY: usize = 1;
/// Sessions held at most; past it the oldest is ended.
pub const MAX_SESSIONS: usize = 1024;
/// Source addresses whose failures are tracked at most (the oldest window is forgotten).
const MAX_TRACKED_SOURCES: usize = 4096;
/// Name of the session cookie.
pub const SESSION_COOKIE: &str = "sv_session";
/// Prefix (and version) of every token.
const TOKEN_PREFIX: &str = "sv1";

/// Errors of the tokens file and of hashing.
#[derive(Debug, thiserror::Error)]
pub enum AuthError {
    /// The tokens file could not be read or written.
    #[error("tokens file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        #[source]
        source: std::io::Error,
    },
    /// A line of the tokens file is malformed.
    #[error("tokens file {path} line {line}: {what}")]
    Line {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        what: String,
    },
    /// A role name is neither `viewer` nor `admin`.
    #[error("unknown role {0:?} (roles: viewer, admin)")]
    Role(String),
    /// A token name is empty or has whitespace.
    #[error("token name {0:?} must be non-empty without spaces")]
    Name(String),
    /// Hashing failed (parameters).
    #[error("argon2: {0}")]
    Hash(String),
    /// The tokens file is readable by group or others.
    #[error(
        "tokens file {path} has mode {mode:o}: it must be readable by its owner only \
         (`chmod 600 {path}`)"
    )]
    Mode {
        /// The file.
        path: PathBuf,
        /// Its permission bits.
        mode: u32,
    },
}

/// What a credential allows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    /// Every read route (the site office screen).
    Viewer,
    /// Reads plus `/api/admin/*` (state and config changes).
    Admin,
}

impl std::str::FromStr for Role {
    type Err = AuthError;
    fn from_str(s: &str) -> Result<Self, AuthError> {
        match s {
            "viewer" => Ok(Role::Viewer),
            "admin" => Ok(Role::Admin),
            other => Err(AuthError::Role(other.to_string())),
        }
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Role::Viewer => "viewer",
            Role::Admin => "admin",
        })
    }
}

/// One line of the tokens file: the hash of a token, never the token.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TokenEntry {
    /// Public id (8 hex digits), also inside the token.
    pub id: String,
    /// What the token allows.
    pub role: Role,
    /// Who or what holds it (e.g. `office-screen`).
    pub name: String,
    /// Argon2id PHC string of the whole token.
    pub hash: String,
}

/// The argon2id hasher with the project's parameters.
pub fn argon2() -> Argon2<'static> {
    // The constants are valid argon2 parameters (checked by a unit test).
    let params = Params::new(ARGON2_M_KIB, ARGON2_T, ARGON2_P, None).unwrap_or_default();
    Argon2::new(Algorithm::Argon2id, Version::V0x13, params)
}

fn random_hex(bytes: usize) -> String {
    let mut b = vec![0u8; bytes];
    rand::rng().fill_bytes(&mut b);
    hex::encode(b)
}

/// A new token for `name` with `role`: the entry to store and the token to show once.
pub fn new_token(name: &str, role: Role) -> Result<(TokenEntry, String), AuthError> {
    if name.is_empty() || name.chars().any(char::is_whitespace) {
        return Err(AuthError::Name(name.to_string()));
    }
    let id = random_hex(4);
    let token = format!("{TOKEN_PREFIX}.{id}.{}", random_hex(32));
    let mut salt = [0u8; 16];
    rand::rng().fill_bytes(&mut salt);
    let salt = SaltString::encode_b64(&salt).map_err(|e| AuthError::Hash(e.to_string()))?;
    let hash = argon2()
        .hash_password(token.as_bytes(), &salt)
        .map_err(|e| AuthError::Hash(e.to_string()))?
        .to_string();
    Ok((
        TokenEntry {
            id,
            role,
            name: name.to_string(),
            hash,
        },
        token,
    ))
}

/// The id inside a well-formed token, else `None`.
pub fn token_id(token: &str) -> Option<&str> {
    let mut parts = token.split('.');
    let (prefix, id, secret) = (parts.next()?, parts.next()?, parts.next()?);
    let hex = |s: &str, n: usize| s.len() == n && s.bytes().all(|b| b.is_ascii_hexdigit());
    (prefix == TOKEN_PREFIX && hex(id, 8) && hex(secret, 64) && parts.next().is_none())
        .then_some(id)
}

/// Reads a tokens file (`#` comments, blank lines; `id role name hash` per line); refuses a
/// file readable by group or others ([`AuthError::Mode`]).
pub fn read_tokens(path: &Path) -> Result<Vec<TokenEntry>, AuthError> {
    parse_tokens(&read_tokens_text(path)?, path)
}

/// The text of a tokens file, refused when group or others may read it.
fn read_tokens_text(path: &Path) -> Result<String, AuthError> {
    let io = |source| AuthError::Io {
        path: path.to_path_buf(),
        source,
    };
    let mut f = std::fs::File::open(path).map_err(io)?;
    check_private(path, &f).map_err(|e| match e {
        PrivateError::Io(source) => io(source),
        PrivateError::Mode(mode) => AuthError::Mode {
            path: path.to_path_buf(),
            mode,
        },
    })?;
    let mut text = String::new();
    std::io::Read::read_to_string(&mut f, &mut text).map_err(io)?;
    Ok(text)
}

/// Why a secret file is not private.
#[derive(Debug)]
pub enum PrivateError {
    /// Its metadata could not be read.
    Io(std::io::Error),
    /// Its permission bits let group or others read or write it.
    Mode(u32),
}

/// Checks that the open file `f` (at `_path`) has no group/other permission bits (unix; elsewhere
/// nothing is checked).
pub fn check_private(_path: &Path, f: &std::fs::File) -> Result<(), PrivateError> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = f.metadata().map_err(PrivateError::Io)?.permissions().mode() & 0o7777;
        if mode & 0o077 != 0 {
            return Err(PrivateError::Mode(mode));
        }
    }
    #[cfg(not(unix))]
    let _ = f;
    Ok(())
}

/// Parses the text of a tokens file (`path` only names it in errors).
pub fn parse_tokens(text: &str, path: &Path) -> Result<Vec<TokenEntry>, AuthError> {
    let mut out: Vec<TokenEntry> = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let err = |what: String| AuthError::Line {
            path: path.to_path_buf(),
            line: i + 1,
            what,
        };
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let f: Vec<&str> = line.split_whitespace().collect();
        let [id, role, name, hash] = f[..] else {
            return Err(err(format!(
                "expected 4 fields `id role name argon2id-hash`, found {}",
                f.len()
            )));
        };
        if id.len() != 8 || !id.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(err(format!("id {id:?} is not 8 hex digits")));
        }
        let role = role.parse::<Role>().map_err(|e| err(e.to_string()))?;
        let parsed = PasswordHash::new(hash).map_err(|e| err(format!("hash: {e}")))?;
        if parsed.algorithm.as_str() != "argon2id" {
            return Err(err(format!(
                "hash algorithm {} (only argon2id is accepted)",
                parsed.algorithm
            )));
        }
        if out.iter().any(|e| e.id == id) {
            return Err(err(format!("id {id} appears twice")));
        }
        out.push(TokenEntry {
            id: id.to_string(),
            role,
            name: name.to_string(),
            hash: hash.to_string(),
        });
    }
    Ok(out)
}

/// The text of a tokens file holding `entries`.
pub fn render_tokens(entries: &[TokenEntry]) -> String {
    let mut s = String::from(
        "# Site Vision dashboard tokens, written by `host tokens add`: id role name argon2id-hash.\n\
         # Only hashes are stored; a lost token is replaced (remove its line, add a new one).\n\
         # A running host re-reads this file every 5 s.\n",
    );
    for e in entries {
        s.push_str(&format!("{} {} {} {}\n", e.id, e.role, e.name, e.hash));
    }
    s
}

/// Writes a tokens file readable by its owner only (it names who holds access).
pub fn write_tokens(path: &Path, entries: &[TokenEntry]) -> Result<(), AuthError> {
    let io = |source| AuthError::Io {
        path: path.to_path_buf(),
        source,
    };
    // A fresh temp file (create_new: never an existing file with a looser mode, nor a
    // symlink planted there), mode 0600 set again after creation (the umask may narrow
    // but never widens it; set_permissions makes it exact).
    let name = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("tokens");
    let tmp = path.with_file_name(format!(".{name}.{}.tmp", random_hex(8)));
    let written = (|| {
        use std::io::Write;
        let mut opts = std::fs::OpenOptions::new();
        opts.write(true).create_new(true);
        #[cfg(unix)]
        std::os::unix::fs::OpenOptionsExt::mode(&mut opts, 0o600);
        let mut f = opts.open(&tmp)?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            f.set_permissions(std::fs::Permissions::from_mode(0o600))?;
        }
        f.write_all(render_tokens(entries).as_bytes())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written.map_err(io)
}

/// Who made a request (inserted into the request's extensions by the access layer).
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct Principal {
    /// The token's id (empty without tokens).
    pub id: String,
    /// The token's name.
    pub name: String,
    /// Its role.
    pub role: Role,
    /// How it was presented: `bearer`, `session` or `none` (loopback without tokens).
    pub via: &'static str,
}

/// Why a credential was not accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Denied {
    /// No credential at all.
    Missing,
    /// A credential that is wrong, unknown or expired.
    Invalid,
    /// Too many failures from this source address lately.
    RateLimited,
    /// An argon2 verification is already running: retry shortly (503).
    Busy,
}

/// How a request presented its credential (kept with the request so a long-lived response,
/// the live updates, can check it is still valid: [`Access::still_valid`]).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Credential {
    /// The SHA-256 of a bearer token that verified.
    Bearer([u8; 32]),
    /// The SHA-256 of a session id.
    Session([u8; 32]),
}

/// The key failures of `ip` are counted under: IPv4 as is, IPv6 by its /64 (one host holds a
/// whole /64), IPv4-mapped IPv6 as the IPv4 address.
pub fn source_key(ip: IpAddr) -> IpAddr {
    match ip {
        IpAddr::V4(_) => ip,
        IpAddr::V6(v6) => match v6.to_ipv4_mapped() {
            Some(v4) => IpAddr::V4(v4),
            None => {
                let s = v6.segments();
                IpAddr::V6(std::net::Ipv6Addr::new(s[0], s[1], s[2], s[3], 0, 0, 0, 0))
            }
        },
    }
}

#[derive(Debug)]
struct Session {
    principal: Principal,
    expires: Instant,
    created: Instant,
}

#[derive(Debug, Default)]
struct State {
    /// Token id → its line of the tokens file.
    entries: HashMap<String, TokenEntry>,
    /// Token id → SHA-256 of the token that verified.
    verified: HashMap<String, [u8; 32]>,
    /// SHA-256 of the session id → session.
    sessions: HashMap<[u8; 32], Session>,
    /// Source → (window start, failures in it).
    failures: HashMap<IpAddr, (Instant, u32)>,
}

/// Checks credentials: the token entries, the verified-token cache, sessions and the
/// per-source failure counts. Cheap to clone.
#[derive(Debug, Clone)]
pub struct Access {
    state: Arc<Mutex<State>>,
    verify_slots: Arc<tokio::sync::Semaphore>,
    session_ttl: Duration,
    max_failures_per_min: u32,
}

fn sha256(bytes: &[u8]) -> [u8; 32] {
    Sha256::digest(bytes).into()
}

/// Equality of two digests in time independent of where they differ.
fn ct_eq(a: &[u8; 32], b: &[u8; 32]) -> bool {
    a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

const FAILURE_WINDOW: Duration = Duration::from_secs(60);

impl Access {
    /// Access over `entries`, sessions lasting `session_ttl`, at most `max_failures_per_min`
    /// failures per source address per minute.
    pub fn new(entries: Vec<TokenEntry>, session_ttl: Duration, max_failures_per_min: u32) -> Self {
        let state = State {
            entries: entries.into_iter().map(|e| (e.id.clone(), e)).collect(),
            ..Default::default()
        };
        Self {
            state: Arc::new(Mutex::new(state)),
            verify_slots: Arc::new(tokio::sync::Semaphore::new(MAX_CONCURRENT_VERIFY)),
            session_ttl,
            max_failures_per_min: max_failures_per_min.max(1),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// How long a session lasts.
    pub fn session_ttl(&self) -> Duration {
        self.session_ttl
    }

    /// Whether `source` (counted by [`source_key`]) is over its failure limit now.
    pub fn rate_limited(&self, source: IpAddr) -> bool {
        let now = Instant::now();
        let key = source_key(source);
        self.lock().failures.get(&key).is_some_and(|(start, n)| {
            now.duration_since(*start) < FAILURE_WINDOW && *n >= self.max_failures_per_min
        })
    }

    /// Counts one failure of `source`; at the table cap the expired windows and then the
    /// oldest one are forgotten (never the whole table: that would reset an attacker too).
    pub fn record_failure(&self, source: IpAddr) {
        let now = Instant::now();
        let key = source_key(source);
        let mut st = self.lock();
        if st.failures.len() >= MAX_TRACKED_SOURCES && !st.failures.contains_key(&key) {
            st.failures
                .retain(|_, (start, _)| now.duration_since(*start) < FAILURE_WINDOW);
            while st.failures.len() >= MAX_TRACKED_SOURCES {
                let Some(oldest) = st
                    .failures
                    .iter()
                    .min_by_key(|(_, (start, _))| *start)
                    .map(|(k, _)| *k)
                else {
                    break;
                };
                st.failures.remove(&oldest);
            }
        }
        let e = st.failures.entry(key).or_insert((now, 0));
        if now.duration_since(e.0) >= FAILURE_WINDOW {
            *e = (now, 0);
        }
        e.1 = e.1.saturating_add(1);
    }

    /// Takes back one counted failure of `source` (the attempt succeeded or never ran).
    fn refund(&self, source: IpAddr) {
        let key = source_key(source);
        if let Some(e) = self.lock().failures.get_mut(&key) {
            e.1 = e.1.saturating_sub(1);
        }
    }

    /// Checks the limit and counts the attempt in one step (so parallel attempts cannot all
    /// pass the check before any is counted).
    fn begin_attempt(&self, source: IpAddr) -> Result<(), Denied> {
        if self.rate_limited(source) {
            return Err(Denied::RateLimited);
        }
        self.record_failure(source);
        Ok(())
    }

    /// Sources whose failures are tracked (for tests).
    pub fn tracked_sources(&self) -> usize {
        self.lock().failures.len()
    }

    fn principal_of(entry: &TokenEntry) -> Principal {
        Principal {
            id: entry.id.clone(),
            name: entry.name.clone(),
            role: entry.role,
            via: "bearer",
        }
    }

    /// The principal of a token whose verification is cached (a hash, no argon2, no limit),
    /// else `None`.
    pub fn cached_token(&self, token: &str) -> Option<Principal> {
        let id = token_id(token)?;
        let digest = sha256(token.as_bytes());
        let st = self.lock();
        let known = st.verified.get(id)?;
        let entry = st.entries.get(id)?;
        ct_eq(known, &digest).then(|| Self::principal_of(entry))
    }

    /// The principal of a bearer token (argon2 on first use, then the cache), without the
    /// failure limit (see [`Access::authenticate`]).
    pub async fn verify_token(&self, token: &str) -> Result<Principal, Denied> {
        if let Some(p) = self.cached_token(token) {
            return Ok(p);
        }
        self.verify_uncached(token).await
    }

    /// A bearer token from `source`: a cached token is accepted at once; any other attempt
    /// is refused past the limit, else counted before it is verified and refunded when it
    /// verifies (or could not run: [`Denied::Busy`]).
    pub async fn authenticate(
        &self,
        token: &str,
        source: IpAddr,
    ) -> Result<(Principal, Credential), Denied> {
        let cred = Credential::Bearer(sha256(token.as_bytes()));
        if let Some(p) = self.cached_token(token) {
            return Ok((p, cred));
        }
        self.begin_attempt(source)?;
        let result = self.verify_uncached(token).await;
        if matches!(result, Ok(_) | Err(Denied::Busy)) {
            self.refund(source);
        }
        result.map(|p| (p, cred))
    }

    async fn verify_uncached(&self, token: &str) -> Result<Principal, Denied> {
        let id = token_id(token).ok_or(Denied::Invalid)?;
        let entry = self.lock().entries.get(id).ok_or(Denied::Invalid)?.clone();
        let digest = sha256(token.as_bytes());
        if self.lock().verified.contains_key(id) {
            // Another token verified under this id: this one differs (cached_token failed).
            return Err(Denied::Invalid);
        }
        // One verification at a time; a second is answered at once, never queued.
        let _slot = self.verify_slots.try_acquire().map_err(|_| Denied::Busy)?;
        let token = token.to_string();
        let hash = entry.hash.clone();
        let ok = tokio::task::spawn_blocking(move || {
            PasswordHash::new(&hash)
                .map(|h| argon2().verify_password(token.as_bytes(), &h).is_ok())
                .unwrap_or(false)
        })
        .await
        .unwrap_or(false);
        let mut st = self.lock();
        // The file may have been reloaded meanwhile: cache only a token whose line is still
        // the one verified (same hash, same role: a demotion during argon2 wins).
        let current = st.entries.get(id).is_some_and(|e| *e == entry);
        if ok && current {
            st.verified.insert(id.to_string(), digest);
            Ok(Self::principal_of(&entry))
        } else {
            Err(Denied::Invalid)
        }
    }

    /// Whether the credential a request was accepted with still stands for `principal`: the
    /// token is still on the file unchanged (its cached verification survives only then) or
    /// the session is alive, with the same role. Checked on every tick of a live stream.
    pub fn still_valid(&self, credential: &Credential, principal: &Principal) -> bool {
        let now = Instant::now();
        let st = self.lock();
        match credential {
            Credential::Bearer(digest) => {
                st.entries
                    .get(&principal.id)
                    .is_some_and(|e| e.role == principal.role)
                    && st
                        .verified
                        .get(&principal.id)
                        .is_some_and(|known| ct_eq(known, digest))
            }
            Credential::Session(key) => st.sessions.get(key).is_some_and(|s| {
                s.expires > now
                    && s.principal.id == principal.id
                    && s.principal.role == principal.role
            }),
        }
    }

    /// Replaces the token entries (the tokens file changed): removed or changed tokens stop
    /// working at once, their cached verifications and sessions included.
    pub fn replace_entries(&self, entries: Vec<TokenEntry>) {
        let entries: HashMap<String, TokenEntry> =
            entries.into_iter().map(|e| (e.id.clone(), e)).collect();
        let mut st = self.lock();
        let same = |old: &HashMap<String, TokenEntry>, id: &str| matches!((old.get(id), entries.get(id)), (Some(a), Some(b)) if a == b);
        let old = std::mem::take(&mut st.entries);
        st.verified.retain(|id, _| same(&old, id));
        st.sessions.retain(|_, s| same(&old, &s.principal.id));
        st.entries = entries;
    }

    /// Re-reads `path` every `period` until `stop` resolves, and applies it when its text
    /// changed ([`Access::replace_entries`]). Fails closed: a file that cannot be read (or
    /// was deleted), is readable by group/others, or fails to parse revokes every token
    /// until it is fixed (logged as an error on each change of state).
    pub async fn watch_file(
        self,
        path: PathBuf,
        period: Duration,
        stop: impl std::future::Future<Output = ()>,
    ) {
        let mut last = read_tokens_text(&path).ok();
        let mut interval = tokio::time::interval(period);
        interval.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => return,
                _ = interval.tick() => {}
            }
            let parsed = read_tokens_text(&path)
                .and_then(|text| parse_tokens(&text, &path).map(|entries| (text, entries)));
            match parsed {
                Ok((text, _)) if last.as_deref() == Some(text.as_str()) => {}
                Ok((text, entries)) => {
                    tracing::info!(file = %path.display(), tokens = entries.len(), "tokens file reloaded");
                    self.replace_entries(entries);
                    last = Some(text);
                }
                Err(e) => {
                    if last.is_some() {
                        tracing::error!(error = %e, "tokens file broken: NO token is accepted until it is fixed");
                    }
                    self.replace_entries(Vec::new());
                    last = None;
                }
            }
        }
    }

    /// The principal of a live session and the credential to re-check it by.
    pub fn session_credential(&self, session_id: &str) -> Result<(Principal, Credential), Denied> {
        self.session(session_id)
            .map(|p| (p, Credential::Session(sha256(session_id.as_bytes()))))
    }

    /// Starts a session for `principal`; returns the session id (the cookie value). Refused
    /// ([`Denied::Invalid`]) when the token's line changed or went since it verified (a
    /// demotion or removal racing the login must not leave a session of the old role).
    pub fn start_session(&self, principal: Principal) -> Result<String, Denied> {
        let id = random_hex(32);
        let now = Instant::now();
        let mut st = self.lock();
        let current = st
            .entries
            .get(&principal.id)
            .is_some_and(|e| e.role == principal.role && e.name == principal.name)
            && st.verified.contains_key(&principal.id);
        if !current {
            return Err(Denied::Invalid);
        }
        st.sessions.retain(|_, s| s.expires > now);
        if st.sessions.len() >= MAX_SESSIONS {
            if let Some(oldest) = st
                .sessions
                .iter()
                .min_by_key(|(_, s)| s.created)
                .map(|(k, _)| *k)
            {
                st.sessions.remove(&oldest);
            }
        }
        st.sessions.insert(
            sha256(id.as_bytes()),
            Session {
                principal: Principal {
                    via: "session",
                    ..principal
                },
                expires: now + self.session_ttl,
                created: now,
            },
        );
        Ok(id)
    }

    /// The principal of a live session.
    pub fn session(&self, session_id: &str) -> Result<Principal, Denied> {
        let key = sha256(session_id.as_bytes());
        let now = Instant::now();
        let mut st = self.lock();
        match st.sessions.get(&key) {
            Some(s) if s.expires > now => Ok(s.principal.clone()),
            Some(_) => {
                st.sessions.remove(&key);
                Err(Denied::Invalid)
            }
            None => Err(Denied::Invalid),
        }
    }

    /// Ends a session (logout); unknown ids are ignored.
    pub fn end_session(&self, session_id: &str) {
        self.lock().sessions.remove(&sha256(session_id.as_bytes()));
    }

    /// Live sessions (for tests and metrics).
    pub fn session_count(&self) -> usize {
        let now = Instant::now();
        self.lock()
            .sessions
            .values()
            .filter(|s| s.expires > now)
            .count()
    }
}

/// The value of cookie `name` in a `Cookie` header value, if present.
pub fn cookie<'a>(header: &'a str, name: &str) -> Option<&'a str> {
    header.split(';').find_map(|pair| {
        let (k, v) = pair.trim().split_once('=')?;
        (k.trim() == name).then(|| v.trim().trim_matches('"'))
    })
}

/// The token of an `Authorization: Bearer <token>` header value, if it is one.
pub fn bearer(header: &str) -> Option<&str> {
    let (scheme, rest) = header.trim().split_once(' ')?;
    scheme
        .eq_ignore_ascii_case("bearer")
        .then(|| rest.trim())
        .filter(|t| !t.is_empty())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn argon2_parameters_are_valid_and_used() {
        let p = Params::new(ARGON2_M_KIB, ARGON2_T, ARGON2_P, None).unwrap();
        assert_eq!(argon2().params(), &p);
        let (entry, token) = new_token("office", Role::Viewer).unwrap();
        assert!(
            entry.hash.starts_with("$argon2id$v=19$m=19456,t=2,p=1$"),
            "{}",
            entry.hash
        );
        assert!(
            !entry.hash.contains(&token[10..]),
            "the secret is not stored"
        );
        assert_eq!(token_id(&token), Some(entry.id.as_str()));
    }

    #[test]
    fn tokens_file_round_trips_and_errors_name_the_line() {
        let (a, _) = new_token("office-screen", Role::Viewer).unwrap();
        let (b, _) = new_token("site-manager", Role::Admin).unwrap();
        let path = Path::new("tokens");
        let text = render_tokens(&[a.clone(), b.clone()]);
        assert_eq!(parse_tokens(&text, path).unwrap(), vec![a.clone(), b]);
        let bad = format!("{text}{} boss x {}\n", "0badc0de", a.hash);
        let e = parse_tokens(&bad, path).unwrap_err().to_string();
        assert!(e.contains("line 6") && e.contains("\"boss\""), "{e}");
        let dup = format!("{text}{} viewer y {}\n", a.id, a.hash);
        let e = parse_tokens(&dup, path).unwrap_err().to_string();
        assert!(e.contains("appears twice"), "{e}");
        let weak = "0000abcd viewer z $argon2i$v=19$m=16,t=2,p=1$c2FsdHNhbHQ$YWFhYWFhYWFhYWFhYWFhYWFhYWFhYWFhYWFhYWFhYWE\n";
        let e = parse_tokens(weak, path).unwrap_err().to_string();
        assert!(e.contains("only argon2id"), "{e}");
        let short = "0000abcd viewer\n";
        assert!(parse_tokens(short, path)
            .unwrap_err()
            .to_string()
            .contains("4 fields"));
    }

    #[tokio::test]
    async fn a_token_verifies_once_then_from_the_cache_and_wrong_ones_fail() {
        let (entry, token) = new_token("office", Role::Admin).unwrap();
        let access = Access::new(vec![entry.clone()], Duration::from_secs(60), 5);
        let p = access.verify_token(&token).await.unwrap();
        assert_eq!((p.name.as_str(), p.role), ("office", Role::Admin));
        assert!(access.lock().verified.contains_key(&entry.id));
        // Cached: same answer; a different secret under the same id still fails.
        assert_eq!(access.verify_token(&token).await.unwrap(), p);
        let mut forged = token.clone();
        let last = forged.pop().unwrap();
        forged.push(if last == '0' { '1' } else { '0' });
        assert_eq!(access.verify_token(&forged).await, Err(Denied::Invalid));
        assert_eq!(access.verify_token("sv1.zz.zz").await, Err(Denied::Invalid));
        // A fresh Access (no cache) rejects the forged token through argon2 as well.
        let fresh = Access::new(vec![entry], Duration::from_secs(60), 5);
        assert_eq!(fresh.verify_token(&forged).await, Err(Denied::Invalid));
    }

    #[tokio::test]
    async fn a_reloaded_file_revokes_removed_tokens_and_their_sessions_at_once() {
        let (a, token_a) = new_token("tablet", Role::Viewer).unwrap();
        let (b, token_b) = new_token("manager", Role::Admin).unwrap();
        let access = Access::new(vec![a.clone(), b.clone()], Duration::from_secs(60), 50);
        let pa = access.verify_token(&token_a).await.unwrap();
        let pb = access.verify_token(&token_b).await.unwrap();
        let (sa, sb) = (
            access.start_session(pa).unwrap(),
            access.start_session(pb).unwrap(),
        );
        // The tablet is lost: its line is removed.
        access.replace_entries(vec![b.clone()]);
        assert_eq!(access.verify_token(&token_a).await, Err(Denied::Invalid));
        assert_eq!(access.session(&sa), Err(Denied::Invalid));
        assert_eq!(
            access.verify_token(&token_b).await.unwrap().role,
            Role::Admin
        );
        assert!(
            access.session(&sb).is_ok(),
            "unchanged tokens keep their sessions"
        );
        // A role change ends the sessions of that token too.
        let demoted = TokenEntry {
            role: Role::Viewer,
            ..b
        };
        access.replace_entries(vec![demoted]);
        assert_eq!(access.session(&sb), Err(Denied::Invalid));
        assert_eq!(
            access.verify_token(&token_b).await.unwrap().role,
            Role::Viewer
        );
    }

    #[tokio::test]
    async fn watch_file_applies_an_edited_tokens_file_and_fails_closed() {
        let dir = std::env::temp_dir().join(format!("host-auth-watch-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tokens");
        let (a, token_a) = new_token("tablet", Role::Viewer).unwrap();
        let (b, token_b) = new_token("screen", Role::Viewer).unwrap();
        write_tokens(&path, std::slice::from_ref(&a)).unwrap();
        let access = Access::new(read_tokens(&path).unwrap(), Duration::from_secs(60), 50);
        let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(access.clone().watch_file(
            path.clone(),
            Duration::from_millis(20),
            async move {
                let _ = stop_rx.await;
            },
        ));
        assert!(access.verify_token(&token_a).await.is_ok());
        assert!(access.verify_token(&token_b).await.is_err());
        write_tokens(&path, &[b]).unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        while access.verify_token(&token_b).await.is_err() {
            assert!(Instant::now() < deadline, "the edited file was not applied");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        assert_eq!(access.verify_token(&token_a).await, Err(Denied::Invalid));
        // Fail closed: a broken, a deleted and a world-readable file each revoke every
        // token; the fixed file brings them back.
        let b_line = read_tokens(&path).unwrap();
        let wait_for = |want_ok: bool, what: &'static str| {
            let access = access.clone();
            let token_b = token_b.clone();
            async move {
                let deadline = Instant::now() + Duration::from_secs(10);
                while access.verify_token(&token_b).await.is_ok() != want_ok {
                    assert!(Instant::now() < deadline, "{what}");
                    tokio::time::sleep(Duration::from_millis(20)).await;
                }
            }
        };
        std::fs::write(&path, "garbage line\n").unwrap();
        wait_for(false, "a broken file kept the tokens").await;
        write_tokens(&path, &b_line).unwrap();
        wait_for(true, "the fixed file was not applied").await;
        std::fs::remove_file(&path).unwrap();
        wait_for(false, "a deleted file kept the tokens").await;
        write_tokens(&path, &b_line).unwrap();
        wait_for(true, "the restored file was not applied").await;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
            wait_for(false, "a world-readable file kept the tokens").await;
            let e = read_tokens(&path).unwrap_err().to_string();
            assert!(e.contains("chmod 600"), "{e}");
        }
        let _ = stop_tx.send(());
        task.await.unwrap();
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[cfg(unix)]
    #[test]
    fn the_tokens_file_is_written_0600_over_a_loose_one_and_no_temp_is_left() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("host-auth-mode-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("tokens");
        std::fs::write(&path, "").unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = read_tokens(&path).unwrap_err().to_string();
        assert!(e.contains("chmod 600") && e.contains("644"), "{e}");
        let (a, _) = new_token("tablet", Role::Viewer).unwrap();
        write_tokens(&path, std::slice::from_ref(&a)).unwrap();
        let mode = std::fs::metadata(&path).unwrap().permissions().mode();
        assert_eq!(mode & 0o777, 0o600, "{mode:o}");
        assert_eq!(read_tokens(&path).unwrap(), vec![a]);
        let left: Vec<_> = std::fs::read_dir(&dir).unwrap().collect();
        assert_eq!(left.len(), 1, "{left:?}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn failures_are_limited_per_source() {
        let access = Access::new(Vec::new(), Duration::from_secs(60), 3);
        let a: IpAddr = "10.0.0.1".parse().unwrap();
        let b: IpAddr = "10.0.0.2".parse().unwrap();
        for _ in 0..3 {
            assert!(!access.rate_limited(a));
            access.record_failure(a);
        }
        assert!(access.rate_limited(a));
        assert!(!access.rate_limited(b));
    }

    #[tokio::test]
    async fn attempts_are_counted_before_verifying_and_refunded_on_success() {
        let (entry, token) = new_token("office", Role::Viewer).unwrap();
        let access = Access::new(vec![entry], Duration::from_secs(60), 2);
        let ip: IpAddr = "10.0.0.9".parse().unwrap();
        // A success costs nothing.
        access.authenticate(&token, ip).await.unwrap();
        assert!(!access.rate_limited(ip));
        let fresh = Access::new(
            access.lock().entries.values().cloned().collect(),
            Duration::from_secs(60),
            2,
        );
        let (_, wrong) = new_token("x", Role::Viewer).unwrap();
        assert_eq!(
            fresh.authenticate(&wrong, ip).await.unwrap_err(),
            Denied::Invalid
        );
        assert_eq!(
            fresh.authenticate("sv1.nope", ip).await.unwrap_err(),
            Denied::Invalid
        );
        assert!(fresh.rate_limited(ip));
        // Over the limit an uncached token is refused unverified ...
        assert_eq!(
            fresh.authenticate(&token, ip).await.unwrap_err(),
            Denied::RateLimited
        );
        // ... while a cached one still passes.
        assert!(access.authenticate(&token, ip).await.is_ok());
        for _ in 0..2 {
            access.record_failure(ip);
        }
        assert!(
            access.authenticate(&token, ip).await.is_ok(),
            "cached token before the limit"
        );
    }

    #[tokio::test]
    async fn a_second_concurrent_verification_is_answered_busy() {
        let (entry, token) = new_token("office", Role::Viewer).unwrap();
        let access = Access::new(vec![entry], Duration::from_secs(60), 50);
        let ip: IpAddr = "10.0.0.9".parse().unwrap();
        let held = access.verify_slots.clone().try_acquire_owned().unwrap();
        assert_eq!(
            access.authenticate(&token, ip).await.unwrap_err(),
            Denied::Busy
        );
        assert!(!access.rate_limited(ip));
        assert_eq!(
            access.lock().failures.get(&ip).map(|e| e.1),
            Some(0),
            "busy is refunded"
        );
        drop(held);
        assert!(access.authenticate(&token, ip).await.is_ok());
    }

    #[test]
    fn ipv6_sources_count_by_64_and_the_table_evicts_the_oldest() {
        let access = Access::new(Vec::new(), Duration::from_secs(60), 2);
        let a: IpAddr = "2001:db8:1:2::1".parse().unwrap();
        let b: IpAddr = "2001:db8:1:2:ffff::7".parse().unwrap();
        let other: IpAddr = "2001:db8:1:3::1".parse().unwrap();
        access.record_failure(a);
        access.record_failure(b);
        assert!(access.rate_limited(a) && access.rate_limited(b));
        assert!(!access.rate_limited(other));
        let mapped: IpAddr = "::ffff:10.1.2.3".parse().unwrap();
        assert_eq!(source_key(mapped), "10.1.2.3".parse::<IpAddr>().unwrap());
        // At the cap the oldest entry goes, the attacker's fresh one stays.
        for i in 0..MAX_TRACKED_SOURCES as u32 {
            access.record_failure(IpAddr::V4(std::net::Ipv4Addr::from(0x0a00_0000 + i)));
        }
        assert_eq!(access.tracked_sources(), MAX_TRACKED_SOURCES);
        assert!(!access.rate_limited(a), "the oldest (a's /64) was evicted");
        access.record_failure(other);
        access.record_failure(other);
        assert!(access.rate_limited(other), "not cleared wholesale");
        assert_eq!(access.tracked_sources(), MAX_TRACKED_SOURCES);
    }

    #[test]
    fn sessions_expire_and_end() {
        let (entry, token) = new_token("n", Role::Viewer).unwrap();
        let access = Access::new(vec![entry.clone()], Duration::from_millis(50), 3);
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()
            .unwrap();
        let who = rt.block_on(access.verify_token(&token)).unwrap();
        let s = access.start_session(who.clone()).unwrap();
        assert_eq!(access.session(&s).unwrap().via, "session");
        assert_eq!(access.session("nope"), Err(Denied::Invalid));
        std::thread::sleep(Duration::from_millis(80));
        assert_eq!(access.session(&s), Err(Denied::Invalid));
        let s = Access::new(vec![entry.clone()], Duration::from_secs(60), 3);
        rt.block_on(s.verify_token(&token)).unwrap();
        let id = s.start_session(who.clone()).unwrap();
        s.end_session(&id);
        assert_eq!(s.session(&id), Err(Denied::Invalid));
        // A demotion between verification and session start: no session of the old role.
        s.replace_entries(vec![TokenEntry {
            role: Role::Admin,
            ..entry
        }]);
        assert_eq!(s.start_session(who), Err(Denied::Invalid));
    }

    #[test]
    fn headers_parse() {
        assert_eq!(
            cookie("a=1; sv_session=abc; b=2", SESSION_COOKIE),
            Some("abc")
        );
        assert_eq!(cookie("a=1", SESSION_COOKIE), None);
        assert_eq!(bearer("Bearer  tok "), Some("tok"));
        assert_eq!(bearer("bearer tok"), Some("tok"));
        assert_eq!(bearer("Basic dXNlcg=="), None);
        assert_eq!(bearer("Bearer "), None);
    }

    proptest! {
        #[test]
        fn header_parsers_never_panic(s in ".{0,200}") {
            let _ = cookie(&s, SESSION_COOKIE);
            let _ = bearer(&s);
            let _ = token_id(&s);
            let _ = parse_tokens(&s, Path::new("t"));
        }
    }
}
