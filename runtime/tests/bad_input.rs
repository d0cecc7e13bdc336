//! Bad input never panics the runtime: any header and payload a process could be sent, and any
//! graph file a user could write, is refused with an error saying what was wrong, or read when
//! it is consistent; an accepted message's accessors stay inside its payload.

use std::path::Path;

use coin_runtime::graph::Graph;
use coin_runtime::schema::{DType, Header, Kind, MAX_PAYLOAD, Progress, Registration, RegistrationReply, Row, SCHEMA_VERSION, View, Writer};
use proptest::prelude::*;
use proptest::test_runner::RngSeed;

const GRAPH: u64 = 0xc01e_0001;

/// A fixed seed, so CI runs the same cases every time; failures print their minimal input.
fn config(cases: u32) -> ProptestConfig {
    ProptestConfig { cases, failure_persistence: None, rng_seed: RngSeed::Fixed(0xc01e), ..ProptestConfig::default() }
}

/// A message as a receiver sees it: its header, and a payload in 8-aligned memory as iceoryx2
/// hands it out.
#[derive(Debug, Clone)]
struct Message {
    kind: Kind,
    space: Option<u32>,
    header: Header,
    words: Vec<u64>,
    len: usize,
}

impl Message {
    fn payload(&self) -> &[u8] {
        &bytemuck::cast_slice(&self.words)[..self.len]
    }

    fn bytes_mut(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut(&mut self.words)[..self.len]
    }

    fn resize(&mut self, len: usize) {
        self.words.resize(len.div_ceil(8), 0);
        self.len = len;
    }
}

fn message(kind: Kind, space: Option<u32>, rows: u32, prompt: (DType, u32), data: (DType, &[u32]), aux_len: u32, fill: impl FnOnce(&mut Writer)) -> Message {
    let mut h = Header::new(kind, GRAPH, 0xabc, space.unwrap_or(0));
    h.seq = 1;
    h.rows = rows;
    (h.prompt_dtype, h.prompt_width) = (prompt.0 as u32, prompt.1);
    h.dtype = data.0 as u32;
    h.rank = data.1.len() as u32;
    h.shape[..data.1.len()].copy_from_slice(data.1);
    h.aux_len = aux_len;
    let len = Writer::len(&h);
    let mut words = vec![0u64; len.div_ceil(8)];
    let mut w = Writer::new(&mut bytemuck::cast_slice_mut(&mut words)[..len], h);
    fill(&mut w);
    Message { kind, space, header: h, words, len }
}

/// One valid message of each shape the graph sends.
fn valid(which: usize) -> Message {
    let row = |r: usize, prompt_len: u16, data_len: u16| Row { env: r as u32, step: 3, obs_space: 1, action_space: 0, prompt_len, data_len };
    match which % 6 {
        0 => message(Kind::Observation, Some(1), 3, (DType::U8, 12), (DType::U8, &[40]), 0, |w| {
            for r in 0..3 {
                w.rows_mut()[r] = row(r, 5 + r as u16, 30);
                w.prompt_u8_mut()[r * 12..r * 12 + 5].copy_from_slice(b"go to");
            }
            w.data_u8_mut().fill(b'x');
        }),
        1 => message(Kind::Observation, Some(0), 2, (DType::U8, 8), (DType::F32, &[2, 3, 4]), 5, |w| {
            for r in 0..2 {
                w.rows_mut()[r] = row(r, 8, 24);
            }
            w.prompt_u8_mut().fill(b'a');
            w.data_f32_mut().iter_mut().enumerate().for_each(|(i, x)| *x = i as f32);
            w.aux_f32_mut().fill(1.0);
        }),
        2 => message(Kind::Embedding, Some(2), 2, (DType::U32, 6), (DType::F32, &[10, 32]), 0, |w| {
            for r in 0..2 {
                w.rows_mut()[r] = row(r, 4, 320);
            }
            w.prompt_u32_mut().iter_mut().enumerate().for_each(|(i, t)| *t = i as u32);
            w.data_f32_mut().fill(0.5);
        }),
        3 => message(Kind::Action, Some(0), 4, (DType::U8, 0), (DType::U32, &[1]), 0, |w| {
            for r in 0..4 {
                w.rows_mut()[r] = row(r, 0, 1);
            }
            w.data_u32_mut().copy_from_slice(&[0, 1, 2, 3]);
        }),
        4 => message(Kind::Progress, None, 1, (DType::U8, 0), (DType::U32, &[Progress::WIDTH as u32]), 0, |w| {
            let p = Progress { steps: 1 << 40, finished: 3, total: 9, ..Progress::default() };
            w.data_u32_mut().copy_from_slice(&p.encode());
        }),
        _ => {
            let json = serde_json::to_vec(&Registration::Remove { space: "grid".into() }).unwrap();
            message(Kind::Register, None, 1, (DType::U8, 0), (DType::U8, &[json.len() as u32]), 0, |w| w.data_u8_mut().copy_from_slice(&json))
        }
    }
}

/// What can go wrong with a message on its way.
#[derive(Debug, Clone)]
enum Mutation {
    /// One of the header's u32 fields (in declaration order, the 4 dims of `shape` among them).
    Field(usize, u32),
    /// `graph`, `sender` or `seq`.
    Wide(usize, u64),
    /// A row's `prompt_len` or `data_len`.
    RowLen(usize, bool, u16),
    Truncate(usize),
    Extend(usize),
    Flip(usize, u8),
}

fn edgy_u32() -> impl Strategy<Value = u32> {
    prop_oneof![0..8u32, Just(u32::MAX), Just(u32::MAX - 1), Just(1 << 31), Just(1 << 16), Just(u16::MAX as u32), any::<u32>()]
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        4 => (0..13usize, edgy_u32()).prop_map(|(f, v)| Mutation::Field(f, v)),
        1 => (0..3usize, prop_oneof![Just(0u64), Just(u64::MAX), Just(GRAPH), any::<u64>()]).prop_map(|(f, v)| Mutation::Wide(f, v)),
        2 => (0..8usize, any::<bool>(), prop_oneof![0..64u16, Just(u16::MAX), any::<u16>()]).prop_map(|(r, p, v)| Mutation::RowLen(r, p, v)),
        2 => any::<usize>().prop_map(Mutation::Truncate),
        1 => (0..4096usize).prop_map(Mutation::Extend),
        2 => (any::<usize>(), 1..=255u8).prop_map(|(i, x)| Mutation::Flip(i, x)),
    ]
}

fn apply(m: &mut Message, mutation: &Mutation) {
    let h = &mut m.header;
    match *mutation {
        Mutation::Field(f, v) => {
            let [s0, s1, s2, s3] = &mut h.shape;
            let fields = [
                &mut h.kind,
                &mut h.schema_version,
                &mut h.space,
                &mut h.rows,
                &mut h.prompt_width,
                &mut h.prompt_dtype,
                &mut h.dtype,
                &mut h.rank,
                s0,
                s1,
                s2,
                s3,
                &mut h.aux_len,
            ];
            *fields.into_iter().nth(f).expect("13 fields") = v;
        }
        Mutation::Wide(f, v) => *[&mut h.graph, &mut h.sender, &mut h.seq][f] = v,
        Mutation::RowLen(r, prompt, v) => {
            let at = r * std::mem::size_of::<Row>() + if prompt { 12 } else { 14 };
            if at + 2 <= m.len {
                m.bytes_mut()[at..at + 2].copy_from_slice(&v.to_le_bytes());
            }
        }
        Mutation::Truncate(n) => {
            let n = n % (m.len + 1);
            m.resize(n);
        }
        Mutation::Extend(n) => m.resize(m.len + n),
        Mutation::Flip(i, x) => {
            if m.len > 0 {
                let i = i % m.len;
                m.bytes_mut()[i] ^= x;
            }
        }
    }
}

/// The payload bytes a header needs, computed wide so that nothing overflows; `None` for an
/// unknown dtype or a row of more elements than a u64 counts.
fn needed(h: &Header) -> Option<u128> {
    let size = |d: u32| DType::from_u32(d).map(|d| d.size() as u128);
    let align = |n: u128| n.div_ceil(8) * 8;
    let rows = h.rows as u128;
    let elems: u128 = h.shape[..h.rank.min(4) as usize].iter().map(|&d| d as u128).product();
    if elems > u64::MAX as u128 {
        return None;
    }
    Some(align(rows * 16) + align(rows * h.prompt_width as u128 * size(h.prompt_dtype)?) + align(rows * elems * size(h.dtype)?) + rows * h.aux_len as u128 * 4)
}

/// Whether a receiver should take the message: every field it checks is right and the payload
/// holds what the header says.
fn consistent(h: &Header, payload: &[u8], kind: Kind, space: Option<u32>) -> bool {
    let fits = h.schema_version == SCHEMA_VERSION
        && h.graph == GRAPH
        && h.kind == kind as u32
        && space.is_none_or(|s| s == h.space)
        && h.rank <= 4
        && needed(h).is_some_and(|n| n <= payload.len() as u128 && n <= MAX_PAYLOAD as u128);
    fits && (0..h.rows as usize).all(|r| {
        let at = r * 16 + 12;
        u16::from_le_bytes([payload[at], payload[at + 1]]) as u32 <= h.prompt_width
    })
}

/// Calls every accessor of an accepted message, as the roles do.
fn read_everything(v: &View) {
    let rows = v.rows();
    assert_eq!(rows.len(), v.header.rows as usize);
    for (r, row) in rows.iter().enumerate() {
        assert!(v.prompt_bytes(r).len() <= row.prompt_len as usize);
        let _ = v.prompt_tokens(r);
    }
    let (u8s, u32s, _, _) = (v.data_u8(), v.data_u32(), v.data_f32(), v.aux_f32());
    let shape = &v.header.shape[..v.header.rank as usize];
    for dtype in [DType::U8, DType::U32, DType::F32] {
        let _ = v.expect_data(dtype, shape);
    }
    let _ = v.expect_finite();
    let _ = Progress::decode(u32s);
    let _ = serde_json::from_slice::<Registration>(u8s);
}

fn receive(m: &Message) {
    let payload = m.payload();
    let should = consistent(&m.header, payload, m.kind, m.space);
    match View::new(&m.header, payload, GRAPH, m.kind, m.space) {
        Ok(v) => {
            assert!(should, "accepted an inconsistent message: {:?}", m.header);
            assert!(v.layout.len <= payload.len());
            read_everything(&v);
        }
        Err(e) => {
            assert!(!should, "refused a consistent message ({e}): {:?}", m.header);
            assert!(!e.to_string().is_empty());
        }
    }
}

#[test]
fn every_valid_message_is_read_whole() {
    for k in 0..6 {
        let m = valid(k);
        let v = View::new(&m.header, m.payload(), GRAPH, m.kind, m.space).unwrap();
        read_everything(&v);
    }
    let p = valid(4);
    let v = View::new(&p.header, p.payload(), GRAPH, Kind::Progress, None).unwrap();
    assert_eq!(Progress::decode(v.data_u32()).unwrap().steps, 1 << 40);
}

#[test]
fn sizes_that_overflow_are_refused_by_name() {
    let mut m = valid(2);
    (m.header.rows, m.header.prompt_width) = (u32::MAX, u32::MAX);
    let e = View::new(&m.header, m.payload(), GRAPH, m.kind, m.space).err().expect("refused");
    assert!(e.to_string().contains(&u32::MAX.to_string()), "{e}");
    m.header.rows = 1;
    m.header.shape = [u32::MAX; 4];
    m.header.rank = 4;
    let e = View::new(&m.header, m.payload(), GRAPH, m.kind, m.space).err().expect("refused");
    assert!(e.to_string().contains(&u32::MAX.to_string()), "{e}");
    // Sizes that fit a usize but not a message.
    m.header.shape = [1 << 14, 1 << 14, 1, 1];
    let e = View::new(&m.header, m.payload(), GRAPH, m.kind, m.space).err().expect("refused");
    assert!(e.to_string().contains("at most 268435456"), "{e}");
    let mut m = valid(0);
    m.header.dtype = 9;
    let e = View::new(&m.header, m.payload(), GRAPH, m.kind, m.space).err().expect("refused");
    assert!(e.to_string().contains("dtype 9"), "{e}");
}

#[test]
fn a_prompt_longer_than_its_width_is_refused_not_read_past() {
    let mut m = valid(0);
    let last = 2 * std::mem::size_of::<Row>() + 12;
    m.bytes_mut()[last..last + 2].copy_from_slice(&200u16.to_le_bytes());
    let e = View::new(&m.header, m.payload(), GRAPH, m.kind, m.space).err().expect("refused");
    assert!(e.to_string().contains("row 2") && e.to_string().contains("200"), "{e}");
}

#[test]
fn data_read_as_another_dtype_stays_in_the_payload() {
    // A u8 text observation read as u32 would be 4 times its section; it reads as nothing.
    let m = valid(0);
    let v = View::new(&m.header, m.payload(), GRAPH, m.kind, m.space).unwrap();
    assert!(v.data_u32().is_empty() && v.data_f32().is_empty() && v.prompt_tokens(0).is_empty());
    assert_eq!(v.data_u8().len(), 120);
}

#[test]
fn a_misaligned_payload_is_refused() {
    let m = valid(2);
    let mut words = m.words.clone();
    words.push(0);
    let shifted = &bytemuck::cast_slice::<u64, u8>(&words)[1..m.len + 1];
    let e = View::new(&m.header, shifted, GRAPH, m.kind, m.space).err().expect("refused");
    assert!(e.to_string().contains("aligned"), "{e}");
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn mutated_messages_are_refused_or_read_in_bounds(which in 0..6usize, mutations in prop::collection::vec(mutation(), 1..5)) {
        let mut m = valid(which);
        for mutation in &mutations {
            apply(&mut m, mutation);
        }
        receive(&m);
    }

    #[test]
    fn arbitrary_headers_and_payloads_are_refused_or_read_in_bounds(
        fields in prop::array::uniform13(edgy_u32()),
        len in 0..2048usize,
        fill in any::<u8>(),
        expect in 0..6usize,
    ) {
        let kinds = [Kind::Observation, Kind::Embedding, Kind::Action, Kind::Progress, Kind::Register, Kind::Done];
        let kind = kinds[expect];
        let mut header = Header::new(kind, GRAPH, 1, 0);
        // Half the headers pass the identity checks, so the size checks see arbitrary values.
        if fields[0] % 2 == 0 {
            (header.kind, header.schema_version) = (fields[1], fields[2]);
        }
        header.space = fields[3] % 3;
        (header.rows, header.prompt_width, header.prompt_dtype) = (fields[4], fields[5], fields[6]);
        (header.dtype, header.rank, header.aux_len) = (fields[7], fields[8] % 6, fields[9]);
        header.shape = [fields[10], fields[11], fields[12], fields[10] ^ fields[11]];
        let mut m = Message { kind, space: Some(fields[3] % 2), header, words: Vec::new(), len: 0 };
        m.resize(len);
        m.bytes_mut().fill(fill);
        receive(&m);
    }

    #[test]
    fn arbitrary_bytes_are_no_registration(bytes in prop::collection::vec(any::<u8>(), 0..256), cut in any::<usize>()) {
        let _ = serde_json::from_slice::<Registration>(&bytes);
        let _ = serde_json::from_slice::<RegistrationReply>(&bytes);
        // Valid JSON cut short or with a byte changed: an error, never a panic.
        let plug = serde_json::to_vec(&Registration::Plug { space: "grid".into(), obs_tokens: 10, d: 32, slots: 0, sender: 7, node: "ab".into(), checkpoint_sha256: "00".into() }).unwrap();
        let cut = cut % (plug.len() + 1);
        prop_assert!(serde_json::from_slice::<Registration>(&plug[..cut]).is_err() || cut == plug.len());
        let mut flipped = plug.clone();
        if let Some(b) = bytes.first() {
            flipped[cut % plug.len()] = *b;
        }
        let _ = serde_json::from_slice::<Registration>(&flipped);
    }
}

/// A graph file that reads.
const GRAPH_FILE: &str = "graph = \"demo\"\nrun = \"runs/tiny\"\ncombos = \"grid:cardinals:go_to,text:rotations:go_to\"\nepisodes = 20\nenvs = 8\nunplugged = [\"text\"]\n\n[[process]]\nname = \"perception-grid\"\nrole = \"perception\"\nspace = \"grid\"\nrestart = \"on-failure\"\n\n[[process]]\nname = \"head\"\nrole = \"action_head\"\nspace = \"cardinals\"\n";

fn read_graph(dir: &Path, text: &str) -> Result<Graph, String> {
    let path = dir.join("graph.toml");
    std::fs::write(&path, text).unwrap();
    let read = Graph::read(&path);
    if let Err(e) = &read {
        assert!(e.contains(&path.display().to_string()), "the error names the file: {e}");
    }
    read
}

#[test]
fn a_valid_graph_file_reads_and_each_bad_value_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let g = read_graph(dir.path(), GRAPH_FILE).unwrap();
    assert_eq!((g.name.as_str(), g.episodes, g.envs, g.combos.len()), ("demo", 20, 8, 2));
    for (good, bad, named) in [
        ("grid:cardinals:go_to,", "grid:cardinal:go_to,", "'cardinal'"),
        ("text:rotations:go_to", "text:rotations", "'text:rotations'"),
        ("episodes = 20", "episodes = -3", "-3"),
        ("episodes = 20", "episodes = 0", "episodes 0"),
        ("envs = 8", "envs = \"many\"", "many"),
        ("graph = \"demo\"", "graph = \"de mo\"", "'de mo'"),
        ("role = \"perception\"", "role = \"perceiver\"", "perceiver"),
        ("space = \"grid\"", "space = \"smell\"", "'smell'"),
        ("space = \"cardinals\"", "space = \"move_nw\"", "move_nw"),
        ("restart = \"on-failure\"", "restart = \"always\"", "always"),
        ("unplugged = [\"text\"]", "unplugged = [\"txt\"]", "'txt'"),
        ("unplugged = [\"text\"]", "colour = 3", "colour"),
        ("name = \"head\"", "name = \"perception-grid\"", "'perception-grid' appears twice"),
        ("episodes = 20\n", "", "episodes"),
    ] {
        let text = GRAPH_FILE.replacen(good, bad, 1);
        assert_ne!(text, GRAPH_FILE, "{good}");
        let e = read_graph(dir.path(), &text).unwrap_err();
        assert!(e.contains(named), "{bad}: {e}");
    }
}

/// What can happen to a graph file in an editor.
#[derive(Debug, Clone)]
enum Edit {
    DeleteLine(usize),
    DuplicateLine(usize),
    /// Replaces a line's value (after `=`) by a token.
    Value(usize, String),
    Insert(usize, String),
    Truncate(usize),
}

fn token() -> impl Strategy<Value = String> {
    prop_oneof![
        Just("\"\"".to_string()),
        Just("-1".to_string()),
        Just("0".to_string()),
        Just("18446744073709551616".to_string()),
        Just("9223372036854775807".to_string()),
        Just("[]".to_string()),
        Just("{}".to_string()),
        Just("\"all\"".to_string()),
        Just("\"*:*:*\"".to_string()),
        Just("\"grid:*:go_to,,\"".to_string()),
        Just("\"env\"".to_string()),
        Just("\"controller\"".to_string()),
        Just("1.5".to_string()),
        Just("true".to_string()),
        Just("\"\u{0}\u{ff}é\"".to_string()),
        "\"[a-z_:*,]{0,12}\"",
        "[ -~]{0,8}",
    ]
}

fn edit() -> impl Strategy<Value = Edit> {
    prop_oneof![
        1 => any::<usize>().prop_map(Edit::DeleteLine),
        1 => any::<usize>().prop_map(Edit::DuplicateLine),
        3 => (any::<usize>(), token()).prop_map(|(l, t)| Edit::Value(l, t)),
        1 => (any::<usize>(), prop_oneof![Just("[[process]]".to_string()), Just("[process]".to_string()), Just("name = \"x\"\nrole = \"env\"".to_string()), Just("json = 1".to_string()), "[ -~]{0,16}"]).prop_map(|(l, t)| Edit::Insert(l, t)),
        1 => any::<usize>().prop_map(Edit::Truncate),
    ]
}

fn edited(text: &str, edits: &[Edit]) -> String {
    let mut lines: Vec<String> = text.lines().map(String::from).collect();
    for e in edits {
        let n = lines.len().max(1);
        match e {
            Edit::DeleteLine(l) if !lines.is_empty() => {
                lines.remove(l % n);
            }
            Edit::DuplicateLine(l) if !lines.is_empty() => lines.insert(l % n, lines[l % n].clone()),
            Edit::Value(l, t) if !lines.is_empty() => {
                let line = &mut lines[l % n];
                if let Some(eq) = line.find('=') {
                    line.replace_range(eq + 1.., &format!(" {t}"));
                }
            }
            Edit::Insert(l, t) => lines.insert(l % (lines.len() + 1), t.clone()),
            Edit::Truncate(at) => {
                let all = lines.join("\n");
                let mut at = at % (all.len() + 1);
                while !all.is_char_boundary(at) {
                    at -= 1;
                }
                lines = all[..at].lines().map(String::from).collect();
            }
            _ => {}
        }
    }
    lines.join("\n")
}

proptest! {
    #![proptest_config(config(256))]

    #[test]
    fn edited_graph_files_read_or_say_why(edits in prop::collection::vec(edit(), 1..5)) {
        let dir = tempfile::tempdir().unwrap();
        let text = edited(GRAPH_FILE, &edits);
        if let Ok(g) = read_graph(dir.path(), &text) {
            // What reads is whole: every process has its streams, and the counts are positive.
            prop_assert!(g.episodes > 0 && g.envs > 0 && !g.combos.is_empty());
            prop_assert!(g.processes.iter().all(|p| !p.inputs.is_empty() && !p.outputs.is_empty()));
        }
    }

    #[test]
    fn arbitrary_text_is_no_graph_file(text in prop_oneof!["[ -~\n]{0,200}", any::<String>(), "(graph|run|combos|episodes|envs|process|role|space|=|\"|\\[|\\]|\n| |[0-9]){0,60}"]) {
        let dir = tempfile::tempdir().unwrap();
        let _ = read_graph(dir.path(), &text);
    }
}

#[test]
fn a_graph_file_that_is_not_text_or_not_there_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("graph.toml");
    std::fs::write(&path, [0xff, 0xfe, 0x00, b'=']).unwrap();
    let e = Graph::read(&path).unwrap_err();
    assert!(e.contains("graph.toml"), "{e}");
    let e = Graph::read(&dir.path().join("absent.toml")).unwrap_err();
    assert!(e.contains("absent.toml"), "{e}");
}
