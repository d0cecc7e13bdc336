//! The graph file of `coin launch GRAPH.toml`: the graph's id, what it plays, and each process
//! with its role, module checkpoint, streams and restart policy.
//!
//! ```toml
//! graph = "demo"
//! run = "runs/tiny"               # the modules' run folder
//! combos = "grid:cardinals:go_to,text:rotations:go_to"
//! episodes = 20                   # per combination, on evaluation seeds
//! envs = 64                       # played at once
//!
//! [[process]]
//! name = "perception-grid"
//! role = "perception"
//! space = "grid"
//! restart = "never"               # or "on-failure" (the default)
//! ```
//!
//! Processes not listed are added with the defaults: the env worker, a perception process per
//! observation space of `combos` (but those of `unplugged = ["list", ...]`, whose module is to
//! be plugged in later with `coin plug`), the controller, an action head per action space.
//!
//! A graph may span hosts: each `[[host]]` has a name and the zenoh endpoint its `coin bridge`
//! listens on, and a process names its host (by default the first, where `coin launch` runs):
//!
//! ```toml
//! [[host]]
//! name = "a"
//! endpoint = "tcp/10.0.0.1:7447"
//! [[host]]
//! name = "b"
//! endpoint = "tcp/10.0.0.2:7447"
//!
//! [[process]]
//! name = "perception-grid"
//! role = "perception"
//! space = "grid"
//! host = "b"
//! ```

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use coin_env::{ActionSpace, Combination, ObservationSpace, parse_spec};
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Role {
    Env,
    Perception,
    Controller,
    ActionHead,
}

impl Role {
    /// Its name in graph files.
    pub fn name(self) -> &'static str {
        match self {
            Role::Env => "env",
            Role::Perception => "perception",
            Role::Controller => "controller",
            Role::ActionHead => "action_head",
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    Never,
    /// Restarted when it dies or fails, up to `launcher::MAX_RESTARTS` times.
    #[default]
    OnFailure,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProcessSpec {
    pub name: String,
    pub role: Role,
    /// The observation space (perception) or action space (action head).
    #[serde(default)]
    pub space: Option<String>,
    /// A run folder for this process's module instead of the graph's.
    #[serde(default)]
    pub run: Option<PathBuf>,
    #[serde(default)]
    pub restart: Restart,
    /// The host it runs on (a `[[host]]` name; the first host without one).
    #[serde(default)]
    pub host: Option<String>,
    /// The streams it reads and writes (derived from the role; listed for people).
    #[serde(default)]
    pub inputs: Vec<String>,
    #[serde(default)]
    pub outputs: Vec<String>,
}

fn default_envs() -> usize {
    64
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GraphFile {
    pub graph: String,
    pub run: PathBuf,
    pub combos: String,
    pub episodes: usize,
    #[serde(default = "default_envs")]
    pub envs: usize,
    #[serde(default)]
    pub json: Option<PathBuf>,
    /// Observation spaces whose perception module is not started with the graph.
    #[serde(default)]
    pub unplugged: Vec<String>,
    /// For a graph across hosts: the folder (the same path on every host) holding each host's
    /// `ca.pem`, `cert.pem` and `key.pem`; its bridges then talk TLS with mutual
    /// authentication, and take only the graph's hosts' certificates for `coin/<graph>/**`.
    #[serde(default)]
    pub tls: Option<PathBuf>,
    #[serde(default, rename = "host")]
    pub hosts: Vec<Host>,
    #[serde(default, rename = "process")]
    pub processes: Vec<ProcessSpec>,
}

/// A host of a graph that spans several, and the zenoh endpoint its bridge listens on
/// (`tcp/ADDRESS:PORT`, or `tls/...`).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Host {
    pub name: String,
    pub endpoint: String,
}

/// A graph ready to launch: every process, checked.
#[derive(Debug, Clone, PartialEq)]
pub struct Graph {
    pub name: String,
    pub run: PathBuf,
    pub combos: Vec<Combination>,
    pub episodes: usize,
    pub envs: usize,
    pub json: Option<PathBuf>,
    pub unplugged: Vec<ObservationSpace>,
    /// Empty for a graph on one host; else the first is the launcher's.
    pub hosts: Vec<Host>,
    /// See [`GraphFile::tls`].
    pub tls: Option<PathBuf>,
    /// Every process, its `host` filled in when the graph spans hosts.
    pub processes: Vec<ProcessSpec>,
}

impl Graph {
    /// The processes of host `name` (all of them for a graph on one host).
    pub fn processes_on(&self, name: Option<&str>) -> Vec<&ProcessSpec> {
        self.processes.iter().filter(|p| p.host.as_deref() == name).collect()
    }

    /// The launcher's host, if the graph spans hosts.
    pub fn first_host(&self) -> Option<&Host> {
        self.hosts.first()
    }

    pub fn obs_spaces(&self) -> Vec<ObservationSpace> {
        self.combos.iter().map(|c| c.obs).collect::<BTreeSet<_>>().into_iter().collect()
    }

    pub fn action_spaces(&self) -> Vec<ActionSpace> {
        self.combos.iter().map(|c| c.action).collect::<BTreeSet<_>>().into_iter().collect()
    }

    /// The graph a `--run --combos ...` launch builds: every process with its defaults.
    pub fn new(name: &str, run: &Path, combos: Vec<Combination>, episodes: usize, envs: usize, json: Option<PathBuf>) -> Result<Graph, String> {
        Ok(Graph { json, ..Graph::unplugged(name, run, combos, episodes, envs, &[])? })
    }

    /// The graph built with every default but `unplugged` spaces' perception processes left out.
    pub fn unplugged(name: &str, run: &Path, combos: Vec<Combination>, episodes: usize, envs: usize, unplugged: &[ObservationSpace]) -> Result<Graph, String> {
        GraphFile {
            graph: name.into(),
            run: run.into(),
            combos: coin_env::spaces::format_spec(&combos),
            episodes,
            envs,
            json: None,
            unplugged: unplugged.iter().map(|s| s.name().to_string()).collect(),
            tls: None,
            hosts: vec![],
            processes: vec![],
        }
        .resolve()
    }

    /// Checks, before any process starts, that every process's run holds the module it loads.
    pub fn check_modules(&self) -> Result<(), String> {
        use coin_modules::checkpoint::RunDir;
        use coin_modules::train::RunManifest;
        for p in &self.processes {
            let (kind, space) = match p.role {
                Role::Env => continue,
                Role::Perception => ("perception", p.space.as_deref()),
                Role::Controller => ("controller", None),
                Role::ActionHead => ("action_head", p.space.as_deref()),
            };
            let run = RunDir(p.run.clone().unwrap_or_else(|| self.run.clone()));
            let manifest = RunManifest::read(&run).map_err(|e| e.to_string())?;
            let dir = manifest.modules(&run).map_err(|e| e.to_string())?.module(kind, space);
            if !dir.join("model.safetensors").exists() {
                let what = space.map_or(kind.to_string(), |s| format!("{kind} module for {s}"));
                let plug = if p.role == Role::Perception { ", or leave it out with --unplugged and plug one in with `coin plug train`" } else { "" };
                return Err(format!(
                    "the run in {} has no {what} (process '{}'); train one with `coin train --init {} ...`{plug}",
                    run.0.display(),
                    p.name,
                    run.0.display()
                ));
            }
        }
        Ok(())
    }

    /// The graph as a graph file (every process listed, paths as they are): what the other
    /// hosts of a graph that spans hosts get from the first.
    pub fn to_toml(&self) -> String {
        let file = GraphFile {
            graph: self.name.clone(),
            run: self.run.clone(),
            combos: coin_env::spaces::format_spec(&self.combos),
            episodes: self.episodes,
            envs: self.envs,
            json: self.json.clone(),
            unplugged: self.unplugged.iter().map(|s| s.name().to_string()).collect(),
            tls: self.tls.clone(),
            hosts: self.hosts.clone(),
            processes: self.processes.clone(),
        };
        toml::to_string(&file).expect("a graph serializes")
    }

    /// [`Graph::to_toml`]'s inverse.
    pub fn from_toml(text: &str) -> Result<Graph, String> {
        let file: GraphFile = toml::from_str(text).map_err(|e| format!("not a valid graph file: {e}"))?;
        file.resolve()
    }

    pub fn read(path: &Path) -> Result<Graph, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("cannot read {}: {e}", path.display()))?;
        let file: GraphFile = toml::from_str(&text).map_err(|e| format!("{} is not a valid graph file: {e}", path.display()))?;
        // Absolute, so that the graph means the same when written elsewhere (the bridge's copy).
        let base = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
        let base = std::path::absolute(base).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut g = file.resolve().map_err(|e| format!("{}: {e}", path.display()))?;
        // Paths in the file are relative to it.
        if g.run.is_relative() {
            g.run = base.join(&g.run);
        }
        for p in &mut g.processes {
            if let Some(r) = &p.run
                && r.is_relative()
            {
                p.run = Some(base.join(r));
            }
        }
        if let Some(j) = &g.json
            && j.is_relative()
        {
            g.json = Some(base.join(j));
        }
        if let Some(t) = &g.tls
            && t.is_relative()
        {
            g.tls = Some(base.join(t));
        }
        Ok(g)
    }
}

/// A graph id names its services and nodes: 1 to 64 letters, digits, - and _.
pub fn check_id(id: &str) -> Result<(), String> {
    if id.is_empty() || id.len() > 64 || !id.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
        return Err(format!("graph id '{id}' must be 1 to 64 letters, digits, - and _"));
    }
    Ok(())
}

fn spec(name: &str, role: Role, space: Option<&str>) -> ProcessSpec {
    ProcessSpec { name: name.into(), role, space: space.map(Into::into), run: None, restart: Restart::default(), host: None, inputs: vec![], outputs: vec![] }
}

impl GraphFile {
    /// Checks the file and adds the processes it leaves out.
    pub fn resolve(self) -> Result<Graph, String> {
        check_id(&self.graph)?;
        let combos = parse_spec(&self.combos).map_err(|e| format!("combos: {e}"))?;
        if self.episodes == 0 || self.envs == 0 {
            return Err(format!("episodes {} and envs {} must be positive", self.episodes, self.envs));
        }
        let obs: BTreeSet<ObservationSpace> = combos.iter().map(|c| c.obs).collect();
        let acts: BTreeSet<ActionSpace> = combos.iter().map(|c| c.action).collect();
        let unplugged: BTreeSet<ObservationSpace> =
            self.unplugged.iter().map(|s| s.parse::<ObservationSpace>().map_err(|e| format!("unplugged: {e}"))).collect::<Result<_, _>>()?;
        if let Some(t) = &self.tls
            && self.hosts.is_empty()
        {
            return Err(format!("tls = '{}' is for a graph across hosts, and this one lists no [[host]]", t.display()));
        }
        let mut hosts = BTreeSet::new();
        for h in &self.hosts {
            if h.name.is_empty() || !h.name.chars().all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_') {
                return Err(format!("host name '{}' must be letters, digits, - and _", h.name));
            }
            if !hosts.insert(h.name.as_str()) {
                return Err(format!("host '{}' appears twice", h.name));
            }
            if !(h.endpoint.starts_with("tcp/") || h.endpoint.starts_with("tls/")) || !h.endpoint.contains(':') {
                return Err(format!("host '{}': endpoint '{}' must be tcp/ADDRESS:PORT or tls/ADDRESS:PORT", h.name, h.endpoint));
            }
            // One protocol for the graph: with `tls`, only TLS links are taken.
            match (&self.tls, h.endpoint.starts_with("tls/")) {
                (Some(_), false) => return Err(format!("host '{}': endpoint '{}' must be tls/ADDRESS:PORT, since the graph sets tls", h.name, h.endpoint)),
                (None, true) => return Err(format!("host '{}': endpoint '{}' is TLS, but the graph sets no tls folder of certificates", h.name, h.endpoint)),
                _ => {}
            }
        }
        let mut names = BTreeSet::new();
        for p in &self.processes {
            if let Some(h) = &p.host
                && !hosts.contains(h.as_str())
            {
                let known = if hosts.is_empty() { "the graph lists no [[host]]".to_string() } else { format!("its hosts are {hosts:?}") };
                return Err(format!("process '{}' runs on host '{h}', but {known}", p.name));
            }
            if !names.insert(p.name.clone()) {
                return Err(format!("process name '{}' appears twice", p.name));
            }
            match p.role {
                Role::Perception => {
                    let s = p.space.as_deref().ok_or(format!("process '{}' (perception) needs a space", p.name))?;
                    let s: ObservationSpace = s.parse().map_err(|e| format!("process '{}': {e}", p.name))?;
                    if !obs.contains(&s) {
                        return Err(format!("process '{}' perceives {s}, which no combination of the graph uses", p.name));
                    }
                    if unplugged.contains(&s) {
                        return Err(format!("process '{}' perceives {s}, which the graph lists as unplugged", p.name));
                    }
                }
                Role::ActionHead => {
                    let s = p.space.as_deref().ok_or(format!("process '{}' (action head) needs a space", p.name))?;
                    let s: ActionSpace = s.parse().map_err(|e| format!("process '{}': {e}", p.name))?;
                    if !acts.contains(&s) {
                        return Err(format!("process '{}' acts in {s}, which no combination of the graph uses", p.name));
                    }
                }
                Role::Env | Role::Controller if p.space.is_some() => {
                    return Err(format!("process '{}' ({:?}) takes no space", p.name, p.role));
                }
                _ => {}
            }
        }
        let mut processes = self.processes.clone();
        let has = |role: Role, space: Option<&str>| self.processes.iter().any(|p| p.role == role && (space.is_none() || p.space.as_deref() == space));
        for role in [Role::Env, Role::Controller] {
            let n = self.processes.iter().filter(|p| p.role == role).count();
            if n > 1 {
                return Err(format!("a graph has one {role:?} process, this one has {n}"));
            }
        }
        if !has(Role::Env, None) {
            processes.push(spec("env", Role::Env, None));
        }
        for s in obs.difference(&unplugged) {
            if !has(Role::Perception, Some(s.name())) {
                processes.push(spec(&format!("perception-{s}"), Role::Perception, Some(s.name())));
            }
        }
        if !has(Role::Controller, None) {
            processes.push(spec("controller", Role::Controller, None));
        }
        for a in &acts {
            if !has(Role::ActionHead, Some(a.name())) {
                processes.push(spec(&format!("action-head-{a}"), Role::ActionHead, Some(a.name())));
            }
        }
        let first = self.hosts.first().map(|h| h.name.clone());
        for p in &mut processes {
            let (i, o) = streams(p.role, p.space.as_deref(), &obs, &acts);
            p.inputs = i;
            p.outputs = o;
            if p.host.is_none() {
                p.host = first.clone();
            }
        }
        let unplugged = unplugged.into_iter().collect();
        Ok(Graph {
            name: self.graph,
            run: self.run,
            combos,
            episodes: self.episodes,
            envs: self.envs,
            json: self.json,
            unplugged,
            hosts: self.hosts,
            tls: self.tls,
            processes,
        })
    }
}

/// The streams a role reads and writes.
fn streams(role: Role, space: Option<&str>, obs: &BTreeSet<ObservationSpace>, acts: &BTreeSet<ActionSpace>) -> (Vec<String>, Vec<String>) {
    let list = |stream: &str, names: Vec<&str>| names.into_iter().map(|s| format!("{stream}/{s}")).collect::<Vec<_>>();
    let obs: Vec<&str> = obs.iter().map(|s| s.name()).collect();
    let acts: Vec<&str> = acts.iter().map(|s| s.name()).collect();
    match role {
        Role::Env => (list("action", acts), list("obs", obs)),
        Role::Perception => (list("obs", vec![space.unwrap_or("")]), list("emb", vec![space.unwrap_or("")])),
        Role::Controller => (list("emb", ObservationSpace::ALL.iter().map(|s| s.name()).collect()), list("actemb", acts)),
        Role::ActionHead => (list("actemb", vec![space.unwrap_or("")]), list("action", vec![space.unwrap_or("")])),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_processes_are_added_and_bad_ones_refused_by_name() {
        let g = Graph::new("g1", Path::new("runs/x"), parse_spec("grid:cardinals:go_to,text:rotations:go_to").unwrap(), 3, 8, None).unwrap();
        let names: Vec<&str> = g.processes.iter().map(|p| p.name.as_str()).collect();
        assert_eq!(names, ["env", "perception-text", "perception-grid", "controller", "action-head-cardinals", "action-head-rotations"]);
        assert_eq!(g.processes[3].inputs.len(), 6, "the controller reads every space's stream");
        let combos = parse_spec("grid:cardinals:go_to,text:rotations:go_to").unwrap();
        let g = Graph::unplugged("g1", Path::new("runs/x"), combos, 3, 8, &[ObservationSpace::Text]).unwrap();
        assert!(!g.processes.iter().any(|p| p.name == "perception-text"));
        assert_eq!(g.unplugged, [ObservationSpace::Text]);
        let bad = |toml: &str| GraphFile::resolve(toml::from_str(toml).unwrap()).unwrap_err();
        let base = "graph = \"g\"\nrun = \"r\"\ncombos = \"grid:cardinals:go_to\"\nepisodes = 1\n";
        assert!(bad(&format!("{base}[[process]]\nname = \"p\"\nrole = \"perception\"\nspace = \"text\"\n")).contains("no combination"));
        assert!(bad(&format!("{base}[[process]]\nname = \"p\"\nrole = \"perception\"\n")).contains("needs a space"));
        assert!(bad(&format!("{base}[[process]]\nname = \"p\"\nrole = \"perception\"\nspace = \"smell\"\n")).contains("'smell'"));
        let two = format!("{base}[[process]]\nname = \"a\"\nrole = \"controller\"\n[[process]]\nname = \"b\"\nrole = \"controller\"\n");
        assert!(bad(&two).contains("one Controller"));
        assert!(toml::from_str::<GraphFile>(&format!("{base}colour = 1\n")).unwrap_err().to_string().contains("colour"));
        assert!(bad(&base.replace("\"g\"", "\"a b\"")).contains("'a b'"));
        assert!(bad(&format!("{base}unplugged = [\"smell\"]\n")).contains("'smell'"));
        assert!(bad(&format!("{base}unplugged = [\"grid\"]\n[[process]]\nname = \"p\"\nrole = \"perception\"\nspace = \"grid\"\n")).contains("unplugged"));
    }

    #[test]
    fn processes_are_placed_on_hosts_and_bad_placements_refused_by_name() {
        let base = "graph = \"g\"\nrun = \"r\"\ncombos = \"grid:cardinals:go_to,text:cardinals:go_to\"\nepisodes = 1\n";
        let hosts = "[[host]]\nname = \"a\"\nendpoint = \"tcp/10.0.0.1:7447\"\n[[host]]\nname = \"b\"\nendpoint = \"tcp/10.0.0.2:7447\"\n";
        let placed = format!("{base}{hosts}[[process]]\nname = \"perception-grid\"\nrole = \"perception\"\nspace = \"grid\"\nhost = \"b\"\n");
        let g = GraphFile::resolve(toml::from_str(&placed).unwrap()).unwrap();
        let on = |h: &str| g.processes_on(Some(h)).iter().map(|p| p.name.clone()).collect::<Vec<_>>();
        assert_eq!(on("b"), ["perception-grid"]);
        assert_eq!(on("a"), ["env", "perception-text", "controller", "action-head-cardinals"], "the rest on the first host");
        assert_eq!(g.first_host().unwrap().name, "a");
        let one = Graph::new("g1", Path::new("r"), parse_spec("grid:cardinals:go_to").unwrap(), 1, 1, None).unwrap();
        assert_eq!(one.processes_on(None).len(), one.processes.len(), "a graph on one host places nothing");
        let bad = |toml: &str| GraphFile::resolve(toml::from_str(toml).unwrap()).unwrap_err();
        assert!(bad(&placed.replace("host = \"b\"", "host = \"c\"")).contains("host 'c'"));
        assert!(bad(&format!("{base}[[process]]\nname = \"e\"\nrole = \"env\"\nhost = \"b\"\n")).contains("no [[host]]"));
        assert!(bad(&placed.replace("tcp/10.0.0.2:7447", "10.0.0.2")).contains("endpoint '10.0.0.2'"));
        assert!(bad(&placed.replace("name = \"b\"", "name = \"a\"")).contains("host 'a' appears twice"));
        assert_eq!(Graph::from_toml(&g.to_toml()).unwrap(), g, "the graph crosses to the other hosts as it is");
        // TLS: all endpoints or none, and only across hosts.
        let tls = format!("tls = \"certs\"\n{}", placed.replace("tcp/", "tls/"));
        let g = GraphFile::resolve(toml::from_str(&tls).unwrap()).unwrap();
        assert_eq!(g.tls.as_deref(), Some(Path::new("certs")));
        assert_eq!(Graph::from_toml(&g.to_toml()).unwrap(), g, "tls crosses too");
        assert!(bad(&tls.replacen("tls/", "tcp/", 1)).contains("endpoint 'tcp/10.0.0.1:7447' must be tls/"));
        assert!(bad(&placed.replacen("tcp/", "tls/", 1)).contains("sets no tls folder"));
        assert!(bad(&format!("tls = \"certs\"\n{base}")).contains("lists no [[host]]"));
    }

    #[test]
    fn a_graph_files_relative_paths_become_absolute_so_a_copy_elsewhere_means_the_same() {
        // A folder given by a relative path, as `coin launch graph.toml` gives its file.
        let dir = tempfile::tempdir_in(".").unwrap();
        let relative = Path::new(".").join(dir.path().file_name().unwrap()).join("g.toml");
        let hosts = "[[host]]\nname = \"a\"\nendpoint = \"tls/10.0.0.1:7447\"\n";
        std::fs::write(&relative, format!("graph = \"g\"\nrun = \"r\"\ncombos = \"grid:cardinals:go_to\"\nepisodes = 1\ntls = \"certs\"\n{hosts}")).unwrap();
        let g = Graph::read(&relative).unwrap();
        let here = dir.path().canonicalize().unwrap();
        assert!(g.run.is_absolute() && g.run.parent().unwrap().canonicalize().unwrap() == here, "{}", g.run.display());
        let tls = g.tls.expect("tls");
        assert!(tls.is_absolute() && tls.parent().unwrap().canonicalize().unwrap() == here, "{}", tls.display());
    }
}
