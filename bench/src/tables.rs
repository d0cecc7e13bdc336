//! The performance guide's tables, made from the committed results: every block of
//! `docs/performance.md` between `<!-- bench:NAME -->` and `<!-- /bench:NAME -->` whose
//! `bench/results/NAME.json` exists is written anew from that file, as one line naming the
//! machine and the benchmark's tables. The machine is the JSON's own (`machine`, `cpu` or `host`,
//! where one is a string); where the file records none, the block's `Measured on` line is
//! kept. A table no result holds (training's forward and backward per module, printed only under
//! `COIN_BENCH_PARTS=1`) is kept as the block has it. Blocks without a result file (the world,
//! the process graph) are left as they are.
//!
//! `coin-bench tables` rewrites the guide (a temporary file beside it, renamed over it);
//! `--check` writes nothing and fails where a block differs, which a test does on the committed
//! files, so the guide's tables cannot drift from the results.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use clap::Args;
use serde_json::Value;

#[derive(Args)]
pub struct TablesArgs {
    /// The benchmarks' results, one NAME.json each.
    #[arg(long, default_value = "bench/results")]
    results: PathBuf,
    /// The guide whose `<!-- bench:NAME -->` blocks are rewritten.
    #[arg(long, default_value = "docs/performance.md")]
    doc: PathBuf,
    /// Write nothing; fail, naming them, if any block differs from what would be written.
    #[arg(long)]
    check: bool,
}

pub fn run(a: TablesArgs) -> anyhow::Result<()> {
    let doc = std::fs::read_to_string(&a.doc).with_context(|| format!("reading {}", a.doc.display()))?;
    let made = remake(&doc, &a.results).with_context(|| format!("{}", a.doc.display()))?;
    let stale: Vec<&str> = made.blocks.iter().filter(|b| b.changed).map(|b| b.name.as_str()).collect();
    if a.check {
        if !stale.is_empty() {
            bail!("{}: the blocks {} differ from {} (`coin-bench tables` rewrites them)", a.doc.display(), stale.join(", "), a.results.display());
        }
        println!("{}: every block with a result matches {}", a.doc.display(), a.results.display());
        return Ok(());
    }
    if !stale.is_empty() {
        write_atomically(&a.doc, &made.text)?;
    }
    for b in &made.blocks {
        println!("{}: {}", b.name, if b.changed { "rewrote" } else { "unchanged" });
    }
    Ok(())
}

/// One regenerated block: whether its text changed.
struct Made {
    name: String,
    changed: bool,
}

/// The guide with its blocks made anew.
struct Remade {
    text: String,
    blocks: Vec<Made>,
}

/// Makes every block whose result exists anew; says on stderr which blocks are left as they
/// are, which results have no block, and the first line that differs in each changed block.
fn remake(doc: &str, results: &Path) -> anyhow::Result<Remade> {
    let blocks = blocks(doc)?;
    let named: Vec<&str> = blocks.iter().map(|b| b.name.as_str()).collect();
    for entry in std::fs::read_dir(results).with_context(|| format!("reading {}", results.display()))? {
        let path = entry.with_context(|| format!("reading {}", results.display()))?.path();
        if path.extension().is_some_and(|e| e == "json") && path.file_stem().and_then(|s| s.to_str()).is_some_and(|s| !named.contains(&s)) {
            eprintln!("{}: the guide has no block for it", path.display());
        }
    }
    let mut text = String::with_capacity(doc.len());
    let mut made = Vec::new();
    let mut at = 0;
    for b in &blocks {
        let old = &doc[b.start..b.end];
        let path = results.join(format!("{}.json", b.name));
        let json = match std::fs::read_to_string(&path) {
            Ok(s) => s,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                eprintln!("{}: no {}; the block is left as it is", b.name, path.display());
                continue;
            }
            Err(e) => return Err(e).with_context(|| format!("reading {}", path.display())),
        };
        let json: Value = serde_json::from_str(&json).with_context(|| format!("{}: not JSON", path.display()))?;
        let new = block(&b.name, &json, old).with_context(|| format!("{}: the {} tables", path.display(), b.name))?;
        if new != old {
            let line = old.lines().zip(new.lines()).position(|(o, n)| o != n).unwrap_or(old.lines().count().min(new.lines().count()));
            eprintln!(
                "{}: line {} of the block differs:\n  now:  {}\n  made: {}",
                b.name,
                line + 1,
                old.lines().nth(line).unwrap_or("(the end)"),
                new.lines().nth(line).unwrap_or("(the end)")
            );
        }
        text.push_str(&doc[at..b.start]);
        text.push_str(&new);
        at = b.end;
        made.push(Made { name: b.name.clone(), changed: new != old });
    }
    text.push_str(&doc[at..]);
    Ok(Remade { text, blocks: made })
}

/// A block of the guide: its name and the byte range of its text, from the line after
/// `<!-- bench:NAME -->` to the start of the line `<!-- /bench:NAME -->`.
struct Block {
    name: String,
    start: usize,
    end: usize,
}

/// The guide's blocks, in order; refuses an unclosed, nested, stray or repeated marker.
fn blocks(doc: &str) -> anyhow::Result<Vec<Block>> {
    let mut blocks: Vec<Block> = Vec::new();
    let mut open: Option<(String, usize, usize)> = None;
    let mut at = 0;
    for (i, line) in doc.split_inclusive('\n').enumerate() {
        let next = at + line.len();
        let marker = line.trim().strip_prefix("<!-- ").and_then(|m| m.strip_suffix(" -->"));
        if let Some(name) = marker.and_then(|m| m.strip_prefix("bench:")) {
            if let Some((open, n, _)) = &open {
                bail!("line {}: `<!-- bench:{name} -->` inside the block `{open}` of line {n}, before its `<!-- /bench:{open} -->`", i + 1);
            }
            if blocks.iter().any(|b| b.name == name) {
                bail!("line {}: a second `<!-- bench:{name} -->`", i + 1);
            }
            open = Some((name.to_string(), i + 1, next));
        } else if let Some(name) = marker.and_then(|m| m.strip_prefix("/bench:")) {
            match open.take() {
                Some((open, _, start)) if open == name => blocks.push(Block { name: open, start, end: at }),
                Some((open, n, _)) => {
                    bail!("line {}: `<!-- /bench:{name} -->` closes the block `{open}` of line {n}; expected `<!-- /bench:{open} -->`", i + 1)
                }
                None => bail!("line {}: `<!-- /bench:{name} -->` without a `<!-- bench:{name} -->` before it", i + 1),
            }
        }
        at = next;
    }
    if let Some((name, n, _)) = open {
        bail!("`<!-- bench:{name} -->` of line {n} has no `<!-- /bench:{name} -->` after it");
    }
    Ok(blocks)
}

/// A block's new text: the machine's line, then the tables, a blank line between each two.
fn block(name: &str, json: &Value, old: &str) -> anyhow::Result<String> {
    let j = J { v: json, at: String::new() };
    let (tables, keep): (Vec<String>, &[&str]) = match name {
        "train" => (train(&j)?, &["| module"]),
        "python" => (python(&j)?, &[]),
        "scaleout" => (scaleout(&j)?, &[]),
        "hotplug" => (hotplug(&j)?, &[]),
        "watch" => (watch(&j)?, &[]),
        "soak" => (soak(&j)?, &[]),
        _ => bail!("`coin-bench tables` has no tables for `{name}`: add them to bench/src/tables.rs"),
    };
    let machine = ["machine", "cpu", "host"].iter().find_map(|k| json[*k].as_str());
    let machine = match machine {
        // Named as the guide's reader finds it, wherever `--results` pointed.
        Some(m) => format!("Measured on {m} (bench/results/{name}.json)."),
        None => old
            .lines()
            .find(|l| l.starts_with("Measured on"))
            .context("the JSON names no machine (`machine`, `cpu` or `host`) and the block has no `Measured on` line to keep")?
            .to_string(),
    };
    let kept = old.split("\n\n").map(str::trim).filter(|t| keep.iter().any(|k| t.starts_with(k)));
    let parts: Vec<String> = std::iter::once(machine).chain(tables).chain(kept.map(String::from)).collect();
    Ok(parts.join("\n\n") + "\n")
}

/// A place in a result, and the path to it for errors.
struct J<'a> {
    v: &'a Value,
    at: String,
}

impl<'a> J<'a> {
    fn get(&self, key: &str) -> J<'a> {
        let v: &'a Value = self.v;
        J { v: &v[key], at: if self.at.is_empty() { key.to_string() } else { format!("{}.{key}", self.at) } }
    }

    fn fail<T>(&self, what: &str) -> anyhow::Result<T> {
        match self.v {
            Value::Null => bail!("`{}` is missing (expected {what})", self.at),
            v => bail!("`{}` is {v}, not {what}", self.at),
        }
    }

    fn f64(&self) -> anyhow::Result<f64> {
        self.v.as_f64().map_or_else(|| self.fail("a number"), Ok)
    }

    fn u64(&self) -> anyhow::Result<u64> {
        self.v.as_u64().map_or_else(|| self.fail("a count"), Ok)
    }

    fn str(&self) -> anyhow::Result<&'a str> {
        self.v.as_str().map_or_else(|| self.fail("a string"), Ok)
    }

    fn arr(&self) -> anyhow::Result<Vec<J<'a>>> {
        let v: &'a Value = self.v;
        match v.as_array() {
            Some(a) => Ok(a.iter().enumerate().map(|(i, v)| J { v, at: format!("{}[{i}]", self.at) }).collect()),
            None => self.fail("a list"),
        }
    }

    fn keys(&self) -> anyhow::Result<Vec<&'a str>> {
        let v: &'a Value = self.v;
        match v.as_object() {
            Some(o) => Ok(o.keys().map(String::as_str).collect()),
            None => self.fail("an object"),
        }
    }
}

/// A table: its header and rows, the rule under the header.
fn table(head: &[&str], rows: Vec<Vec<String>>) -> String {
    // An empty cell is `| |`, as the guide writes its spacer columns.
    let line = |cells: &mut dyn Iterator<Item = &str>| cells.fold("|".to_string(), |l, c| if c.is_empty() { l + " |" } else { format!("{l} {c} |") });
    let mut out = vec![line(&mut head.iter().copied()), format!("|{}", "---|".repeat(head.len()))];
    out.extend(rows.iter().map(|r| line(&mut r.iter().map(String::as_str))));
    out.join("\n")
}

/// A whole number with thousands separators: 1,234,567.
fn int(x: f64) -> String {
    let digits = format!("{:.0}", x.abs());
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i) % 3 == 0 {
            out.push(',');
        }
        out.push(c);
    }
    if x.round() < 0.0 { format!("-{out}") } else { out }
}

/// Three significant figures, no more than two decimals: 0.38, 3.11, 25.5, 218.
fn sig3(x: f64) -> String {
    match x.abs() {
        a if a < 9.995 => format!("{x:.2}"),
        a if a < 99.95 => format!("{x:.1}"),
        _ => format!("{x:.0}"),
    }
}

/// A duration given in µs: three significant figures, in µs below a millisecond, else in ms.
fn micros(us: f64) -> String {
    if us.abs() < 999.5 { format!("{} µs", sig3(us)) } else { format!("{} ms", sig3(us / 1e3)) }
}

/// A message size: 64 B, 4 KiB, 16 MiB.
fn size(bytes: u64) -> String {
    match bytes {
        b if b >= 1 << 20 && b % (1 << 20) == 0 => format!("{} MiB", b >> 20),
        b if b >= 1 << 10 && b % (1 << 10) == 0 => format!("{} KiB", b >> 10),
        b => format!("{b} B"),
    }
}

/// The smallest and the largest of some numbers.
fn range(v: &[f64]) -> (f64, f64) {
    (v.iter().copied().fold(f64::INFINITY, f64::min), v.iter().copied().fold(f64::NEG_INFINITY, f64::max))
}

/// Training per batch size, and inference per environment count, beside PyTorch.
fn train(j: &J) -> anyhow::Result<Vec<String>> {
    let parts = |side: &J| -> anyhow::Result<String> {
        Ok(format!("{:.1} / {:.1} / {:.1}", side.get("forward_ms").f64()?, side.get("backward_ms").f64()?, side.get("optimizer_ms").f64()?))
    };
    let mut batches = Vec::new();
    for b in j.get("batches").arr()? {
        let (ours, torch) = (b.get("ours"), b.get("torch"));
        batches.push(vec![
            b.get("batch").u64()?.to_string(),
            int(ours.get("samples_per_sec").f64()?),
            parts(&ours)?,
            int(torch.get("samples_per_sec").f64()?),
            parts(&torch)?,
            format!("**{:.2}**", b.get("ratio").f64()?),
        ]);
    }
    let mut inference = Vec::new();
    for r in j.get("inference").arr()? {
        inference.push(vec![
            r.get("environments").u64()?.to_string(),
            sig3(r.get("ours").get("ms").f64()?),
            sig3(r.get("torch").get("ms").f64()?),
            format!("{:.2}", r.get("ratio").f64()?),
        ]);
    }
    Ok(vec![
        table(
            &["batch", "ours samples/s", "forward / backward / optimizer ms", "PyTorch samples/s", "forward / backward / optimizer ms", "ours / PyTorch"],
            batches,
        ),
        table(&["inference, environments", "ours ms", "PyTorch ms (`no_grad`)", "ours / PyTorch (speed)"], inference),
    ])
}

/// One env through `gym.make` beside MiniGrid; the native vector env beside `SyncVectorEnv`;
/// `Agent.act` beside `coin eval`.
fn python(j: &J) -> anyhow::Result<Vec<String>> {
    let single = j.get("single");
    let rate = |k: &str| single.get(k).f64().map(int);
    let rates = |ks: &[&str]| ks.iter().map(|k| rate(k)).collect::<anyhow::Result<Vec<_>>>().map(|v| v.join(" / "));
    let gym = table(
        &["through `gym.make`, one env", "steps/s", "", "MiniGrid, same API", "steps/s"],
        vec![
            vec!["COIN grid".into(), rate("coin grid")?, String::new(), "Empty-8x8 symbolic".into(), rate("MiniGrid-Empty-8x8-v0 symbolic")?],
            vec!["COIN top_view (64 px)".into(), rate("coin top_view")?, String::new(), "Empty-8x8 RGB".into(), rate("MiniGrid-Empty-8x8-v0 rgb")?],
            vec![
                "COIN text / symbol / list / side_view".into(),
                rates(&["coin text", "coin symbol", "coin list", "coin side_view"])?,
                String::new(),
                "BabyAI-GoToLocal symbolic / RGB".into(),
                rates(&["BabyAI-GoToLocal-v0 symbolic", "BabyAI-GoToLocal-v0 rgb"])?,
            ],
        ],
    );
    // The keys are "SPACE N=K".
    let vector = j.get("vector");
    let mut ns: Vec<u64> = Vec::new();
    for k in vector.keys()? {
        let n = k.split_once(" N=").and_then(|(_, n)| n.parse().ok()).with_context(|| format!("`vector.{k}`: not `SPACE N=COUNT`"))?;
        if !ns.contains(&n) {
            ns.push(n);
        }
    }
    ns.sort_unstable();
    let mut head = vec!["vector env, steps/s".to_string()];
    head.extend(ns.iter().enumerate().map(|(i, n)| if i == 0 { format!("N = {n}") } else { n.to_string() }));
    let mut rows = Vec::new();
    for (label, space, side) in [
        ("native, grid", "grid", "native"),
        ("`SyncVectorEnv` over `CoinEnv`, grid", "grid", "sync"),
        ("native, top_view", "top_view", "native"),
        ("`SyncVectorEnv`, top_view", "top_view", "sync"),
    ] {
        let mut row = vec![label.to_string()];
        for n in &ns {
            row.push(int(vector.get(&format!("{space} N={n}")).get(side).f64()?));
        }
        rows.push(row);
    }
    let vector = table(&head.iter().map(String::as_str).collect::<Vec<_>>(), rows);
    let agent = j.get("agent");
    let ratios: Vec<f64> = agent.get("agent / coin eval rounds").arr()?.iter().map(J::f64).collect::<anyhow::Result<_>>()?;
    let (lo, hi) = range(&ratios);
    let agent = table(
        &[
            format!("trained agent, N = {}, `{}`", agent.get("num_envs").u64()?, agent.get("combination").str()?).as_str(),
            format!("median of {} rounds", ratios.len()).as_str(),
        ],
        vec![
            vec!["`Agent.act` with the native vector env, steps/s".into(), int(agent.get("steps_per_s").f64()?)],
            vec!["`coin eval`, steps/s".into(), int(agent.get("coin_eval_steps_per_s").f64()?)],
            vec!["`Agent.act` / `coin eval` (range over the rounds)".into(), format!("{:.2} ({lo:.2}–{hi:.2})", agent.get("agent / coin eval").f64()?)],
        ],
    );
    Ok(vec![gym, vector, agent])
}

/// Per hop, one host beside across; end to end, perception on the other host beside all on one.
fn scaleout(j: &J) -> anyhow::Result<Vec<String>> {
    let mut hops = Vec::new();
    for h in j.get("hop").arr()? {
        let (local, remote) = (h.get("one_host"), h.get("across"));
        hops.push(vec![
            size(h.get("bytes").u64()?),
            micros(local.get("p50_us").f64()?),
            micros(local.get("p99_us").f64()?),
            micros(remote.get("p50_us").f64()?),
            micros(remote.get("p99_us").f64()?),
            format!("{:.1} ×", h.get("p50_ratio").f64()?),
        ]);
    }
    let mut tables = vec![table(&["per hop", "one host p50", "p99", "across p50", "p99", "across / one host (p50)"], hops)];
    // Absent when the benchmark ran with --hops-only.
    if j.get("end_to_end").v.is_null() {
        return Ok(tables);
    }
    let mut rows = Vec::new();
    let mut runs = 0;
    for e in j.get("end_to_end").arr()? {
        let rounds = e.get("rounds").arr()?;
        runs = runs.max(rounds.len());
        let rates = |side: &str| -> anyhow::Result<String> {
            let v: Vec<f64> = rounds.iter().map(|r| r.get(side).get("steps_per_s").f64()).collect::<anyhow::Result<_>>()?;
            let (lo, hi) = range(&v);
            Ok(format!("{} – {}", int(lo), int(hi)))
        };
        let ratios: Vec<f64> = rounds.iter().map(|r| r.get("ratio").f64()).collect::<anyhow::Result<_>>()?;
        let (lo, hi) = range(&ratios);
        // A gain reads with a minus sign, not a hyphen.
        let cost = format!("{:.1}", e.get("cost_percent_median").f64()?).replace('-', "−");
        rows.push(vec![
            e.get("envs").u64()?.to_string(),
            rates("one_host")?,
            rates("perception_on_b")?,
            format!("{:.3} ({lo:.3} – {hi:.3}): cost {cost} %", e.get("ratio_median").f64()?),
            format!("{:.2} cores", e.get("bridge_cores_median").f64()?),
            format!("{:.0} %", e.get("bridge_share_of_graph_cpu_median").f64()? * 100.0),
        ]);
    }
    let one_host = format!("one host steps/s ({runs} runs)");
    tables.push(table(
        &["environments", one_host.as_str(), "perception on b steps/s", "across / one host, median (range)", "bridges' CPU", "share of the graph's CPU"],
        rows,
    ));
    Ok(tables)
}

/// A module's start to registration and to its first step; the gradient round trip; the other
/// environments' rate with a trainer.
fn hotplug(j: &J) -> anyhow::Result<Vec<String>> {
    let (plug, other) = (j.get("plug"), j.get("other_envs"));
    let mut rows = vec![
        vec!["perception process start → registered".into(), format!("{} ms", sig3(plug.get("start_to_registered_ms").f64()?))],
        vec!["perception process start → first served step".into(), format!("{} ms", sig3(plug.get("start_to_first_step_ms").f64()?))],
    ];
    for g in j.get("gradient_round_trip").arr()? {
        rows.push(vec![
            format!("gradient round trip, batch {}: services / in process", g.get("batch").u64()?),
            format!("{} ms / {} ms = {:.2} ×", sig3(g.get("services_ms").f64()?), sig3(g.get("in_process_ms").f64()?), g.get("ratio").f64()?),
        ]);
    }
    rows.push(vec![
        "other environments' steps/s, with a trainer / without".into(),
        format!(
            "{} / {} = {:.2} ×",
            int(other.get("with_trainer_steps_per_s").f64()?),
            int(other.get("without_trainer_steps_per_s").f64()?),
            other.get("ratio").f64()?
        ),
    ]);
    Ok(vec![table(&["hot-plug", "figure"], rows)])
}

fn watch(j: &J) -> anyhow::Result<Vec<String>> {
    let mut rows = Vec::new();
    for r in j.get("watch").arr()? {
        let ratios: Vec<f64> = r.get("ratio_by_round").arr()?.iter().map(|x| x.f64()).collect::<anyhow::Result<_>>()?;
        let (lo, hi) = range(&ratios);
        rows.push(vec![
            int(r.get("envs").f64()?),
            int(r.get("steps_per_s_watched").f64()?),
            int(r.get("steps_per_s_unwatched").f64()?),
            format!("{:.3} × ({lo:.3}–{hi:.3})", r.get("ratio").f64()?),
            format!("{} / {}", micros(r.get("p99_us_watched").f64()?), micros(r.get("p99_us_unwatched").f64()?)),
            format!("{} / {}", int(r.get("lost_watched").f64()?), int(r.get("lost_unwatched").f64()?)),
        ]);
    }
    Ok(vec![table(&["environments", "steps/s watched", "unwatched", "ratio (rounds)", "step p99 watched / unwatched", "lost"], rows)])
}

/// Whole minutes where they are whole: 10, 0.5.
fn minutes(seconds: f64) -> String {
    let m = seconds / 60.0;
    if (m - m.round()).abs() < 0.05 { format!("{m:.0}") } else { format!("{m:.1}") }
}

/// The sweep and the soak: steps/s, latency, messages; every process's memory over the soak.
fn soak(j: &J) -> anyhow::Result<Vec<String>> {
    let soak = j.get("soak");
    let chosen = soak.get("envs").u64()?;
    // One decimal below 150 ms, whole milliseconds above.
    let ms = |x: f64| if x < 149.95 { format!("{x:.1}") } else { format!("{x:.0}") };
    let figures = |s: &J| -> anyhow::Result<[String; 3]> {
        let l = s.get("latency_ms");
        Ok([
            int(s.get("steps_per_s").f64()?),
            format!("{} / {} / {} / {} ms", ms(l.get("p50").f64()?), ms(l.get("p90").f64()?), ms(l.get("p99").f64()?), ms(l.get("max").f64()?)),
            format!("{} / {}", int(s.get("messages_received").f64()?), int(s.get("messages_lost").f64()?)),
        ])
    };
    let mut rows = Vec::new();
    for s in j.get("sweep").arr()? {
        let envs = s.get("envs").u64()?;
        let [rate, latency, messages] = figures(&s)?;
        let seconds = format!("{:.0} s", s.get("seconds").f64()?);
        rows.push(if envs == chosen {
            vec![format!("**{envs}** ({seconds})"), format!("**{rate}**"), latency, messages]
        } else {
            vec![format!("{envs} ({seconds})"), rate, latency, messages]
        });
    }
    let [rate, latency, messages] = figures(&soak)?;
    let length = minutes(soak.get("seconds").f64()?);
    rows.push(vec![format!("**{chosen}, {length} minute{}**", if length == "1" { "" } else { "s" }), format!("**{rate}**"), latency, messages]);
    let runs = table(&["environments", "steps/s", "step latency p50 / p90 / p99 / max", "messages received / lost"], rows);

    // Memory at 1 and 6 minutes (the samples nearest) and at the end (the last sample).
    let samples = soak.get("memory").arr()?;
    let times: Vec<f64> = samples.iter().map(|s| s.get("seconds").f64()).collect::<anyhow::Result<_>>()?;
    let last = samples.len().checked_sub(1).context("`soak.memory` has no samples")?;
    let nearest = |t: f64| (0..samples.len()).min_by(|&a, &b| (times[a] - t).abs().total_cmp(&(times[b] - t).abs())).unwrap_or(last);
    let mut columns: Vec<(String, usize)> =
        [1.0_f64, 6.0].into_iter().filter(|m| m * 60.0 < times[last]).map(|m| (format!("{m} min"), nearest(m * 60.0))).collect();
    columns.push((format!("{length} min"), last));
    let rss = |at: usize, process: &str| samples[at].get("rss_kib").get(process).f64().map(|kib| kib / 1024.0);
    let first = columns[0].1;
    // Several processes in one cell: at the first column each, later the largest growth since.
    let each = |at: usize, processes: &[String], one: &dyn Fn(&[f64]) -> String| -> anyhow::Result<String> {
        let now: Vec<f64> = processes.iter().map(|p| rss(at, p.as_str())).collect::<anyhow::Result<_>>()?;
        if at == first {
            return Ok(one(&now));
        }
        let then: Vec<f64> = processes.iter().map(|p| rss(first, p.as_str())).collect::<anyhow::Result<_>>()?;
        let growth = now.iter().zip(&then).map(|(n, t)| n - t).fold(0.1, f64::max);
        Ok(format!("+{growth:.1} MiB or less"))
    };
    let listed = |v: &[f64]| format!("{} MiB", v.iter().map(|m| format!("{m:.1}")).collect::<Vec<_>>().join(" / "));
    let spread = |v: &[f64]| {
        let (lo, hi) = range(v);
        if format!("{lo:.1}") == format!("{hi:.1}") { format!("{lo:.1} MiB") } else { format!("{lo:.1}–{hi:.1} MiB") }
    };
    let heads: Vec<String> = samples[first].get("rss_kib").keys()?.into_iter().filter(|p| p.starts_with("action-head-")).map(String::from).collect();
    let names = |ps: &[&str]| ps.iter().map(|p| p.to_string()).collect::<Vec<_>>();
    let mut rows = Vec::new();
    for (label, processes) in [("env worker", names(&["env"])), ("controller", names(&["controller"]))] {
        let mut row = vec![label.to_string()];
        for (_, at) in &columns {
            row.push(listed(&[rss(*at, processes[0].as_str())?]));
        }
        rows.push(row);
    }
    let mut row = vec!["perception, TopView / SideView".to_string()];
    for (_, at) in &columns {
        row.push(listed(&[rss(*at, "perception-top_view")?, rss(*at, "perception-side_view")?]));
    }
    rows.push(row);
    let small = names(&["perception-text", "perception-symbol", "perception-list", "perception-grid"]);
    for (label, processes, one) in [
        ("perception, Text / Symbol / List / Grid", &small, &listed as &dyn Fn(&[f64]) -> String),
        ("each action head", &heads, &spread as &dyn Fn(&[f64]) -> String),
    ] {
        let mut row = vec![label.to_string()];
        for (_, at) in &columns {
            row.push(each(*at, processes, one)?);
        }
        rows.push(row);
    }
    let mut row = vec!["launcher".to_string()];
    for (_, at) in &columns {
        row.push(listed(&[rss(*at, "launcher")?]));
    }
    rows.push(row);
    let mut head = vec!["resident memory"];
    head.extend(columns.iter().map(|(c, _)| c.as_str()));
    Ok(vec![runs, table(&head, rows)])
}

/// Writes `text` to a temporary file beside `path`, then renames it over `path`.
fn write_atomically(path: &Path, text: &str) -> anyhow::Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let mut tmp = tempfile::NamedTempFile::new_in(dir).with_context(|| format!("a temporary file in {}", dir.display()))?;
    tmp.write_all(text.as_bytes()).and_then(|()| tmp.as_file().sync_all()).with_context(|| format!("writing {}", tmp.path().display()))?;
    if let Ok(m) = std::fs::metadata(path) {
        tmp.as_file().set_permissions(m.permissions()).with_context(|| format!("the permissions of {}", tmp.path().display()))?;
    }
    tmp.persist(path).with_context(|| format!("renaming a temporary file over {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn committed_tables_match_the_committed_results() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        run(TablesArgs { results: root.join("bench/results"), doc: root.join("docs/performance.md"), check: true }).unwrap();
    }

    #[test]
    fn a_block_without_its_end_marker_is_refused() {
        let doc = "# Guide\n\n<!-- bench:soak -->\nMeasured on a VM.\n\n| a |\n|---|\n| 1 |\n\n<!-- bench:train -->\n<!-- /bench:train -->\n";
        let e = format!("{:#}", blocks(doc).err().expect("an open block is refused"));
        assert!(e.contains("<!-- /bench:soak -->"), "{e}");
        let e = format!("{:#}", blocks("<!-- bench:soak -->\n| a |\n").err().expect("an open block is refused"));
        assert!(e.contains("<!-- /bench:soak -->"), "{e}");
    }

    #[test]
    fn a_block_without_results_is_left_as_it_is() {
        let results = tempfile::tempdir().unwrap();
        let doc = "text\n<!-- bench:env -->\nMeasured on a VM.\n\n| a |\n<!-- /bench:env -->\nmore\n";
        let made = remake(doc, results.path()).unwrap();
        assert_eq!(made.text, doc);
        assert!(made.blocks.is_empty());
    }

    #[test]
    fn figures_are_formatted_as_the_guide_writes_them() {
        assert_eq!([int(682.9), int(1184.6), int(2074947.9), int(0.2)], ["683", "1,185", "2,074,948", "0"]);
        assert_eq!([sig3(0.378), sig3(9.996), sig3(28.955), sig3(218.3)], ["0.38", "10.0", "29.0", "218"]);
        assert_eq!([micros(16.3755), micros(999.7), micros(1031.76), micros(25654.8)], ["16.4 µs", "1.00 ms", "1.03 ms", "25.7 ms"]);
        assert_eq!([size(64), size(4096), size(16 << 20)], ["64 B", "4 KiB", "16 MiB"]);
    }
}
