//! The tokenizer, from the `tokenizers` crate: by default a word-level tokenizer trained on the
//! world's own vocabulary (every word, digit and sign that instructions, action-space
//! descriptions and Text and Symbol observations use); or a local GPT-2 `tokenizer.json`.

use std::path::Path;

use coin_env::observation::{symbol, text};
use coin_env::{ActionSpace, Combination, Episode, InstructionSpace, ObservationSpace, rules::apply};
use tokenizers::models::TrainerWrapper;
use tokenizers::models::wordlevel::{WordLevel, WordLevelTrainer};
use tokenizers::pre_tokenizers::digits::Digits;
use tokenizers::pre_tokenizers::punctuation::Punctuation;
use tokenizers::pre_tokenizers::sequence::Sequence;
use tokenizers::pre_tokenizers::whitespace::WhitespaceSplit;
use tokenizers::{AddedToken, PreTokenizerWrapper, SplitDelimiterBehavior, Tokenizer};

use crate::error::{ModelError, Result};

pub const PAD: &str = "[PAD]";
pub const UNK: &str = "[UNK]";

#[derive(Clone)]
pub struct CoinTokenizer {
    inner: Tokenizer,
}

impl std::fmt::Debug for CoinTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "CoinTokenizer({} tokens)", self.vocab_size())
    }
}

fn tok_err(e: impl std::fmt::Display) -> ModelError {
    ModelError::Tokenizer(e.to_string())
}

/// Sentences that use every word of the world: instructions of every space, the action
/// spaces' descriptions, and Text and Symbol observations of states along expert episodes.
fn world_corpus() -> Vec<String> {
    let mut out: Vec<String> = ActionSpace::ALL.iter().map(|a| a.description()).collect();
    for &ins in InstructionSpace::ALL {
        let combo = Combination::new(ObservationSpace::Text, ActionSpace::Cardinals, ins);
        for seed in 0..300 {
            let e = Episode::sample(combo, seed);
            out.push(e.instruction.text());
            let mut s = e.initial;
            for id in e.expert_actions() {
                out.push(text(&s));
                out.push(symbol(&s));
                apply(&mut s, combo.action.action(id).expect("expert ids are valid"));
            }
        }
    }
    out
}

impl CoinTokenizer {
    /// A word-level tokenizer trained on the world's vocabulary: `[PAD]` is 0, `[UNK]` 1, then
    /// words by frequency (ties alphabetically), the same every time.
    pub fn train_world() -> Result<CoinTokenizer> {
        let model = WordLevel::builder().unk_token(UNK.to_string()).build().map_err(tok_err)?;
        let mut trainer: TrainerWrapper = WordLevelTrainer::builder()
            .show_progress(false)
            .special_tokens(vec![AddedToken::from(PAD, true), AddedToken::from(UNK, true)])
            .build()
            .map_err(tok_err)?
            .into();
        let mut tokenizer = Tokenizer::new(model);
        tokenizer.with_pre_tokenizer(Some(Sequence::new(vec![
            PreTokenizerWrapper::WhitespaceSplit(WhitespaceSplit),
            PreTokenizerWrapper::Punctuation(Punctuation::new(SplitDelimiterBehavior::Isolated)),
            PreTokenizerWrapper::Digits(Digits::new(true)),
        ])));
        tokenizer.train(&mut trainer, world_corpus().into_iter()).map_err(tok_err)?;
        Ok(CoinTokenizer { inner: tokenizer })
    }

    /// Reads a `tokenizer.json` (ours, or a local GPT-2 one).
    pub fn from_file(path: &Path) -> Result<CoinTokenizer> {
        let inner = Tokenizer::from_file(path).map_err(|e| ModelError::Config { path: path.to_path_buf(), what: "tokenizer.json", reason: e.to_string() })?;
        Ok(CoinTokenizer { inner })
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        let json = self.inner.to_string(true).map_err(tok_err)?;
        crate::checkpoint::write_atomically(path, json.as_bytes())
    }

    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// The id that pads sequences (never attended to).
    pub fn pad_id(&self) -> u32 {
        self.inner.token_to_id(PAD).or_else(|| self.inner.token_to_id("<|endoftext|>")).unwrap_or(0)
    }

    /// The id of ".", which ends every sentence of a Text or Symbol observation (`None` for a
    /// tokenizer that splits it otherwise).
    pub fn period_id(&self) -> Option<u32> {
        match self.encode(".").ok()?.as_slice() {
            [id] => Some(*id),
            _ => None,
        }
    }

    pub fn encode(&self, text: &str) -> Result<Vec<u32>> {
        Ok(self.inner.encode_fast(text, false).map_err(tok_err)?.get_ids().to_vec())
    }

    /// Whether `text` has a word the tokenizer does not know.
    pub fn has_unknown(&self, text: &str) -> Result<bool> {
        let unk = self.inner.token_to_id(UNK);
        Ok(unk.is_some_and(|u| self.encode(text).map(|ids| ids.contains(&u)).unwrap_or(true)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_world_tokenizer_knows_every_word_and_is_deterministic() {
        let t = CoinTokenizer::train_world().unwrap();
        assert!(t.vocab_size() < 120, "{}", t.vocab_size());
        assert_eq!(t.pad_id(), 0);
        let ids = t.encode("A @ E x3y5. y S @ x2y0. I: b B.").unwrap();
        assert_eq!(ids.len(), 21, "{ids:?}"); // A @ E x 3 y 5 . y S @ x 2 y 0 . I : b B .
        let again = CoinTokenizer::train_world().unwrap();
        for &space in InstructionSpace::ALL {
            let combo = Combination::new(ObservationSpace::Text, ActionSpace::Rotations, space);
            for seed in 1_000..1_050 {
                let e = Episode::sample(combo, seed);
                for s in [e.instruction.text(), text(&e.initial), symbol(&e.initial)] {
                    assert!(!t.has_unknown(&s).unwrap(), "{s}");
                    assert_eq!(t.encode(&s).unwrap(), again.encode(&s).unwrap());
                }
            }
        }
        assert!(t.has_unknown("a purple box").unwrap());
        let dir = tempfile::tempdir().unwrap();
        t.save(&dir.path().join("tokenizer.json")).unwrap();
        let back = CoinTokenizer::from_file(&dir.path().join("tokenizer.json")).unwrap();
        assert_eq!(back.encode("Go to (1, 3).").unwrap(), t.encode("Go to (1, 3).").unwrap());
    }
}
