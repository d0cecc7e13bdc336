//! `coin bridge --graph-file FILE --host NAME`: the bridge of one host of a graph that spans
//! hosts (see `coin_bridge::bridge`). `coin launch` and `coin host` start it; it runs until
//! Ctrl-C or SIGTERM.

use std::path::PathBuf;

use clap::Args;

use crate::UsageError;

#[derive(Args)]
pub struct BridgeArgs {
    /// The graph file, with its `[[host]]` list.
    #[arg(long)]
    graph_file: PathBuf,
    /// This host's name in the graph file.
    #[arg(long)]
    host: String,
}

#[cfg(feature = "scaleout")]
pub fn run(a: BridgeArgs) -> anyhow::Result<()> {
    use std::sync::atomic::Ordering;

    use coin_bridge::bridge;
    let graph = coin_runtime::graph::Graph::read(&a.graph_file).map_err(UsageError)?;
    bridge::check_host(&graph, &a.host).map_err(|e| UsageError(e.to_string()))?;
    let stop = crate::stop_on_ctrl_c();
    // The launcher stops its children with SIGTERM when Stop cannot reach them.
    let term = stop.clone();
    let _ = crate::stop_on_signal(libc::SIGTERM, term);
    let carried = bridge::Carried::default();
    // SAFETY: getppid has no preconditions.
    let parent = unsafe { libc::getppid() };
    let result = bridge::run(&graph, &a.host, &bridge::BridgeOptions::default(), &stop, &carried);
    // SAFETY: as above.
    if unsafe { libc::getppid() } != parent {
        // Its starter died (the launcher or `coin host`, killed): the graph's other processes
        // here died with it. Remove what they left, and the starter's scratch folder.
        std::thread::sleep(std::time::Duration::from_millis(300));
        let cleaned = coin_runtime::launcher::clean_dead_nodes();
        if let Some(dir) = a.graph_file.parent().filter(|d| d.file_name().is_some_and(|n| n.to_string_lossy().starts_with("coin-"))) {
            let _ = std::fs::remove_dir_all(dir);
        }
        eprintln!("[bridge {}] its starter is gone: removed {cleaned} dead nodes' resources", a.host);
    }
    result?;
    eprintln!(
        "[bridge {}] carried {} messages out and {} in; refused {}",
        a.host,
        carried.out.load(Ordering::Relaxed),
        carried.r#in.load(Ordering::Relaxed),
        carried.refused.load(Ordering::Relaxed)
    );
    Ok(())
}

#[cfg(not(feature = "scaleout"))]
pub fn run(a: BridgeArgs) -> anyhow::Result<()> {
    let _ = (a.graph_file, a.host);
    Err(UsageError("this coin was built without the scaleout feature; build it with `cargo build --release -p coin-cli --features scaleout`".into()).into())
}
