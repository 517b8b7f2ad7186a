//! How long one argon2id token verification takes with the dashboard's parameters (the cost
//! of a login or a first bearer use; later uses hit the SHA-256 cache). Prints the
//! parameters, the median and min/max of N verifications, and the cached check for contrast.
//!
//! `cargo run -j 1 -p host --example token_verify_time [-- N]` (dependencies are built at
//! opt-level 2 in the dev profile, so argon2 runs optimised as in a release build's deps).

use argon2::password_hash::{PasswordHash, PasswordVerifier};
use host::dashboard::auth::{self, Access, Role, ARGON2_M_KIB, ARGON2_P, ARGON2_T};
use std::time::{Duration, Instant};

fn main() -> anyhow::Result<()> {
    let n: usize = std::env::args()
        .nth(1)
        .map(|s| s.parse())
        .transpose()?
        .unwrap_or(20);
    let t = Instant::now();
    let (entry, token) = auth::new_token("bench", Role::Viewer)?;
    let hash_time = t.elapsed();
    let parsed = PasswordHash::new(&entry.hash).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut times: Vec<Duration> = (0..n.max(1))
        .map(|_| {
            let t = Instant::now();
            let ok = auth::argon2()
                .verify_password(token.as_bytes(), &parsed)
                .is_ok();
            assert!(ok, "the token verifies");
            t.elapsed()
        })
        .collect();
    times.sort();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    println!(
        "argon2id m={ARGON2_M_KIB} KiB t={ARGON2_T} p={ARGON2_P}: hash {:.1} ms; verify over {} runs: median {:.1} ms, min {:.1} ms, max {:.1} ms",
        ms(hash_time),
        times.len(),
        ms(times[times.len() / 2]),
        ms(times[0]),
        ms(times[times.len() - 1])
    );
    // The cached path (what every request after the first costs).
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?;
    let access = Access::new(vec![entry], Duration::from_secs(60), 10);
    rt.block_on(async {
        access
            .verify_token(&token)
            .await
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let k = 10_000;
        let t = Instant::now();
        for _ in 0..k {
            access
                .verify_token(&token)
                .await
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        }
        println!(
            "cached bearer check (SHA-256 + constant-time compare): {:.2} µs per request",
            t.elapsed().as_secs_f64() * 1e6 / f64::from(k)
        );
        anyhow::Ok(())
    })?;
    Ok(())
}
