//! Ingest bench placeholder replaced below once the in-process edges exist.
fn main() {}
