//! The site-office service as a library, so the `host` binary, the simulator and the tests
//! run the same code.
