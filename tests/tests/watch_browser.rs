//! The page of `coin watch` in a real browser: headless Chromium (Debian's
//! `chromium-headless-shell`, which `.ci/run` installs) loads it against a live graph, and the
//! page's own script, fed by the event stream, fills in the graph's processes, the served
//! modules, live frames, a rate above zero and the training curves. It writes a screenshot to
//! `target/<profile>/coin-watch.png` (the one in the README is such a screenshot). Where no
//! browser is installed the test says it is skipped.

use std::process::Stdio;
use std::time::Duration;

use coin_testkit::browser::{Browser, find_chromium};
use coin_testkit::http::spawn_watcher;
use coin_testkit::{TRAINED, assert_graph_gone, coin, coin_binary, graph_name, signal, tiny_run};

#[test]
fn the_page_shows_a_live_graph_in_a_real_browser() {
    let Some(chromium) = find_chromium() else {
        eprintln!("skipped: no headless Chromium (`apt install chromium-headless-shell`, or set COIN_CHROMIUM)");
        return;
    };
    let graph = graph_name("browser");
    let goto_run = tiny_run().parent().unwrap().join("goto-run");
    let w = spawn_watcher(coin().args(["watch", "--graph", &graph, "--run"]).arg(&goto_run));
    let addr = w.addr;
    let mut launched = coin()
        // Stopped below; `--for` ends it even if this test fails first.
        .args(["launch", "--graph", &graph, "--combos", TRAINED, "--episodes", "20000", "--envs", "16", "--for", "150", "--run"])
        .arg(tiny_run())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let (width, height) = (1400, 1500);
    let mut b = Browser::launch(&chromium, width, height).unwrap();
    b.open(&format!("http://{addr}/"), width, height).unwrap();
    let patience = Duration::from_secs(120);
    let checks = [
        "document.getElementById('phase').dataset.phase === 'running'",
        "document.querySelectorAll('#graph-view g.node[data-state=\"ready\"]').length === 6",
        "document.querySelectorAll('#served tbody tr[data-served=\"1\"]').length === 3",
        "Number(document.getElementById('rate').dataset.value) > 0",
        "document.querySelectorAll('#episodes img.frame[data-loaded=\"1\"]').length >= 6",
        "document.querySelectorAll('#curves path.curve').length >= 6",
        "document.querySelectorAll('#combos .combo.seen').length === 3",
        // A few seconds of steps/s drawn, for the screenshot.
        "Number(document.getElementById('rate-view').dataset.points) >= 20",
    ];
    for check in checks {
        if let Err(e) = b.wait_for(check, patience) {
            let body = b.eval("document.body.innerText").unwrap_or_default();
            panic!("{e:#}\nthe page said:\n{}", body.as_str().unwrap_or(""));
        }
    }
    // A moment for the frames and curves to be drawn at their newest.
    std::thread::sleep(Duration::from_millis(500));
    let png = b.screenshot().unwrap();
    let shot = tiny_skia::Pixmap::decode_png(&png).expect("the screenshot is a PNG");
    assert!(shot.width() >= width && shot.height() >= 800, "{}x{}", shot.width(), shot.height());
    let path = coin_binary().parent().unwrap().join("coin-watch.png");
    std::fs::write(&path, &png).unwrap();
    eprintln!("the page as the browser drew it: {}", path.display());
    drop(b);
    signal(launched.id(), "INT");
    let _ = launched.wait();
    assert!(w.stop());
    assert_graph_gone(&graph);
}
