//! COIN's runtime: every module its own process, tensors between them over iceoryx2 shared
//! memory. [`schema`] is what the processes agree on, [`transport`] the only code that talks
//! to iceoryx2's ports, [`roles`] one file per process role, [`graph`] the graph file,
//! [`launcher`] starts, supervises and stops a graph, and [`plug`] trains and plugs modules
//! into a running one; [`status`] is what a graph tells `coin watch`. [`icl`] plays the
//! in-context setting with any program as the policy.
//! A graph across hosts is the `coin-bridge` crate's.

pub mod graph;
pub mod icl;
pub mod launcher;
pub mod plug;
pub mod roles;
pub mod schema;
pub mod status;
pub mod supervisor;
pub mod transport;
