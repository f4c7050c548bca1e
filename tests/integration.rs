//! The single integration-test binary: each `mod` below is one area of the suite.
