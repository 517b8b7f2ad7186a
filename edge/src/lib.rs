//! The camera-box pipeline as a library, so the `edge` binary, the simulator and the tests
//! all run the same code.
