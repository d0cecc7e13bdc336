//! COIN's runtime: every module its own process, tensors between them over iceoryx2 shared
//! memory. [`schema`] is what the processes agree on, [`transport`] the only code that talks
//! to iceoryx2's ports, [`roles`] one file per process role, [`graph`] the graph file,
//! [`launcher`] starts, watches and stops a graph, and [`plug`] trains and plugs modules into
//! a running one. [`icl`] plays the in-context setting with any program as the policy.
//! With the `scaleout` feature, [`bridge`] carries a graph's streams between hosts over zenoh
//! and [`host`] runs a host's share of a graph that spans hosts.
//! [`twohosts`] makes two hosts on one machine (network namespaces) to test and measure that.

#[cfg(feature = "scaleout")]
pub mod bridge;
pub mod graph;
#[cfg(feature = "scaleout")]
pub mod host;
pub mod icl;
pub mod launcher;
pub mod plug;
pub mod roles;
pub mod schema;
pub mod transport;
pub mod twohosts;
