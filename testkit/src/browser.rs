//! A real browser for tests: headless Chromium driven over the DevTools protocol on a pipe
//! (`--remote-debugging-pipe`: JSON messages ended by a NUL byte, commands on the browser's
//! file descriptor 3, answers and events on its 4). Every wait is bounded.

use std::io::{BufRead, BufReader, Write};
use std::os::fd::{FromRawFd, OwnedFd};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use base64::Engine;
use serde_json::{Value, json};

/// The headless Chromium on this machine: `$COIN_CHROMIUM`, else the first of Debian's
/// `chromium-headless-shell` and `chromium` (and `google-chrome`) on the PATH.
pub fn find_chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("COIN_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    ["chromium-headless-shell", "chromium", "google-chrome"]
        .iter()
        .flat_map(|name| std::env::split_paths(&path).map(move |dir| dir.join(name)))
        .find(|p| p.is_file())
}

pub struct Browser {
    child: Child,
    commands: std::fs::File,
    answers: crossbeam_channel::Receiver<Value>,
    next_id: u64,
    session: Option<String>,
    _profile: tempfile::TempDir,
}

fn pipe() -> anyhow::Result<(OwnedFd, OwnedFd)> {
    let mut fds = [0; 2];
    // SAFETY: pipe2 writes two descriptors into the array it is given.
    if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) } != 0 {
        bail!("pipe2: {}", std::io::Error::last_os_error());
    }
    // SAFETY: both were just opened and are owned by nothing else.
    Ok(unsafe { (OwnedFd::from_raw_fd(fds[0]), OwnedFd::from_raw_fd(fds[1])) })
}

impl Browser {
    /// Starts `chromium` with a scratch profile and a `width` × `height` window.
    pub fn launch(chromium: &Path, width: u32, height: u32) -> anyhow::Result<Browser> {
        use std::os::fd::AsRawFd;
        let profile = tempfile::tempdir()?;
        let (cmd_read, cmd_write) = pipe()?;
        let (ans_read, ans_write) = pipe()?;
        let mut c = Command::new(chromium);
        c.args(["--headless", "--no-sandbox", "--disable-gpu", "--remote-debugging-pipe", "--no-first-run", "--hide-scrollbars"])
            .arg(format!("--window-size={width},{height}"))
            .arg(format!("--user-data-dir={}", profile.path().display()))
            .arg("about:blank")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null());
        let (r, w) = (cmd_read.as_raw_fd(), ans_write.as_raw_fd());
        // SAFETY: dup2 is async-signal-safe; it runs in the child between fork and exec, and
        // the copies it makes are the browser's protocol pipes (dup2 clears close-on-exec).
        unsafe {
            c.pre_exec(move || {
                // Copies above 4 first: one of the pipes may be 3 or 4 itself, and dup2 onto
                // itself would leave it to close on exec.
                let (r, w) = (libc::fcntl(r, libc::F_DUPFD_CLOEXEC, 10), libc::fcntl(w, libc::F_DUPFD_CLOEXEC, 10));
                if r < 0 || w < 0 || libc::dup2(r, 3) < 0 || libc::dup2(w, 4) < 0 {
                    return Err(std::io::Error::last_os_error());
                }
                Ok(())
            });
        }
        let child = c.spawn().with_context(|| format!("starting {}", chromium.display()))?;
        drop((cmd_read, ans_write));
        let (tx, answers) = crossbeam_channel::unbounded();
        let mut reader = BufReader::new(std::fs::File::from(ans_read));
        std::thread::spawn(move || {
            let mut buf = Vec::new();
            while reader.read_until(0, &mut buf).is_ok_and(|n| n > 0) {
                buf.pop_if(|b| *b == 0);
                if let Ok(v) = serde_json::from_slice::<Value>(&buf)
                    && tx.send(v).is_err()
                {
                    return;
                }
                buf.clear();
            }
        });
        Ok(Browser { child, commands: std::fs::File::from(cmd_write), answers, next_id: 0, session: None, _profile: profile })
    }

    /// Sends one command (to the page, once one is open) and waits up to 30 s for its answer.
    fn call(&mut self, method: &str, params: Value) -> anyhow::Result<Value> {
        self.next_id += 1;
        let id = self.next_id;
        let mut msg = json!({"id": id, "method": method, "params": params});
        if let Some(s) = &self.session {
            msg["sessionId"] = json!(s);
        }
        let mut bytes = serde_json::to_vec(&msg)?;
        bytes.push(0);
        self.commands.write_all(&bytes).with_context(|| format!("sending {method} to the browser"))?;
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let v = self.answers.recv_timeout(left).map_err(|_| anyhow::anyhow!("the browser did not answer {method} within 30 s"))?;
            if v["id"] == json!(id) {
                if let Some(e) = v.get("error") {
                    bail!("the browser refused {method}: {e}");
                }
                return Ok(v["result"].clone());
            }
        }
    }

    /// Opens `url` in a new page of `width` × `height`, which later calls act on.
    pub fn open(&mut self, url: &str, width: u32, height: u32) -> anyhow::Result<()> {
        let target = self.call("Target.createTarget", json!({"url": "about:blank"}))?;
        let id = target["targetId"].as_str().context("a target id")?.to_string();
        let attached = self.call("Target.attachToTarget", json!({"targetId": id, "flatten": true}))?;
        self.session = Some(attached["sessionId"].as_str().context("a session id")?.to_string());
        self.call("Emulation.setDeviceMetricsOverride", json!({"width": width, "height": height, "deviceScaleFactor": 1, "mobile": false}))?;
        self.call("Page.navigate", json!({"url": url}))?;
        Ok(())
    }

    /// The value of the JavaScript expression `expr` in the page.
    pub fn eval(&mut self, expr: &str) -> anyhow::Result<Value> {
        let r = self.call("Runtime.evaluate", json!({"expression": expr, "returnByValue": true}))?;
        if let Some(e) = r.get("exceptionDetails") {
            bail!("`{expr}` threw: {e}");
        }
        Ok(r["result"]["value"].clone())
    }

    /// Evaluates `expr` every 200 ms until it is true, up to `patience`; an error (the page
    /// not loaded yet) counts as not yet. Fails with its last value if it never is.
    pub fn wait_for(&mut self, expr: &str, patience: Duration) -> anyhow::Result<()> {
        let deadline = Instant::now() + patience;
        let guarded = format!("(() => {{ try {{ return ({expr}) === true; }} catch (e) {{ return String(e); }} }})()");
        loop {
            let v = self.eval(&guarded)?;
            if v == json!(true) {
                return Ok(());
            }
            if Instant::now() > deadline {
                bail!("`{expr}` was still {v} after {patience:?}");
            }
            std::thread::sleep(Duration::from_millis(200));
        }
    }

    /// A PNG of the whole page.
    pub fn screenshot(&mut self) -> anyhow::Result<Vec<u8>> {
        let r = self.call("Page.captureScreenshot", json!({"format": "png", "captureBeyondViewport": true}))?;
        let data = r["data"].as_str().context("screenshot data")?;
        Ok(base64::engine::general_purpose::STANDARD.decode(data)?)
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
