//! gRPC wire types of the `vsn.v1` package, shared by the learner and the actors.
//!
//! This crate is a skeleton: the `Learner` service (Register, PushGradients, SubscribeWeights, Status) and its
//! prost/tonic code arrive with distributed training. Nothing here pretends to speak the protocol yet.
