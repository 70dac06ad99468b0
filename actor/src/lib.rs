//! The actor: runs simulator instances, computes A3C gradients and pushes them to the learner over gRPC.
//!
//! This crate is a skeleton. The `actor --learner ADDR` binary arrives with distributed training; until then it
//! ships no binary, so nothing can be started that pretends to train.
