//! Text ↔ token ids through HF `tokenizers` (`tokenizer.json`), plus the prompt
//! layout of the planner.
//!
//! The paper preset uses PaliGemma's tokenizer file. The mini preset uses a
//! word-level tokenizer the project builds from its own task vocabulary
//! ([`CommandTokenizer::build_word_level`]); it is saved as an ordinary
//! `tokenizer.json`, so both load the same way.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use serde_json::json;
use tokenizers::Tokenizer;

use crate::error::ModelError;

/// Special tokens every tokenizer used here must define (Gemma's names).
pub const PAD: &str = "<pad>";
/// End of sequence.
pub const EOS: &str = "<eos>";
/// Beginning of sequence.
pub const BOS: &str = "<bos>";
/// Unknown word (word-level tokenizers only).
pub const UNK: &str = "<unk>";

/// A tokenizer with the ids the planner needs.
#[derive(Clone, Debug)]
pub struct CommandTokenizer {
    inner: Tokenizer,
    source: PathBuf,
    /// Padding id.
    pub pad: u32,
    /// Beginning-of-sequence id.
    pub bos: u32,
    /// End-of-sequence id.
    pub eos: u32,
}

impl CommandTokenizer {
    /// Loads a `tokenizer.json`.
    pub fn from_file(path: &Path) -> Result<Self, ModelError> {
        let inner = Tokenizer::from_file(path)
            .map_err(|e| ModelError::Tokenizer { path: path.to_owned(), message: e.to_string() })?;
        Self::wrap(inner, path.to_owned())
    }

    fn wrap(inner: Tokenizer, source: PathBuf) -> Result<Self, ModelError> {
        let id = |token: &str| {
            inner.token_to_id(token).ok_or_else(|| ModelError::Tokenizer {
                path: source.clone(),
                message: format!("no `{token}` token"),
            })
        };
        Ok(Self { pad: id(PAD)?, bos: id(BOS)?, eos: id(EOS)?, inner, source })
    }

    /// A lower-casing word-level tokenizer over every word and punctuation run of
    /// `texts`, the state-bin numerals `0..state_bins`, and the prompt's own words.
    /// Ids: `<pad>` 0, `<eos>` 1, `<bos>` 2, `<unk>` 3, then the words sorted.
    pub fn build_word_level<'a>(
        texts: impl IntoIterator<Item = &'a str>,
        state_bins: usize,
    ) -> Result<Self, ModelError> {
        let mut words = BTreeSet::new();
        for text in texts.into_iter().chain(PROMPT_WORDS.iter().copied()) {
            words.extend(split_words(&text.to_lowercase()));
        }
        words.extend((0..state_bins).map(|b| b.to_string()));
        let specials = [PAD, EOS, BOS, UNK];
        let mut vocab = serde_json::Map::new();
        for (id, token) in specials.iter().map(|s| s.to_string()).chain(words).enumerate() {
            vocab.insert(token, json!(id));
        }
        let added: Vec<_> = specials
            .iter()
            .enumerate()
            .map(|(id, content)| {
                json!({"id": id, "content": content, "single_word": false, "lstrip": false,
                       "rstrip": false, "normalized": false, "special": true})
            })
            .collect();
        let file = json!({
            "version": "1.0", "truncation": null, "padding": null, "added_tokens": added,
            "normalizer": {"type": "Lowercase"}, "pre_tokenizer": {"type": "Whitespace"},
            "post_processor": null, "decoder": null,
            "model": {"type": "WordLevel", "vocab": vocab, "unk_token": UNK},
        });
        let built = PathBuf::from("<built>");
        let inner: Tokenizer = file.to_string().parse().map_err(|e: tokenizers::Error| {
            ModelError::Tokenizer { path: built.clone(), message: e.to_string() }
        })?;
        Self::wrap(inner, built)
    }

    /// Writes the tokenizer as `tokenizer.json`.
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        self.inner
            .save(path, true)
            .map_err(|e| ModelError::Tokenizer { path: path.to_owned(), message: e.to_string() })
    }

    /// Vocabulary size, special tokens included.
    pub fn vocab_size(&self) -> usize {
        self.inner.get_vocab_size(true)
    }

    /// Token ids of `text`, without special tokens.
    pub fn encode(&self, text: &str) -> Result<Vec<u32>, ModelError> {
        let encoding = self.inner.encode(text, false).map_err(|e| self.error(e))?;
        Ok(encoding.get_ids().to_vec())
    }

    /// Text of `ids`, special tokens dropped.
    pub fn decode(&self, ids: &[u32]) -> Result<String, ModelError> {
        self.inner.decode(ids, true).map_err(|e| self.error(e))
    }

    /// The planner prompt `<bos> Task: … ; History: … ; State: … ; Subtask:`.
    /// `state` is the normalised state in `[-1, 1]`, written as bins `0..state_bins`
    /// (π0.5 writes its state into the prompt the same way).
    pub fn prompt(
        &self,
        instruction: &str,
        history: &[String],
        state: &[f32],
        state_bins: usize,
    ) -> Result<Vec<u32>, ModelError> {
        let bins: Vec<String> = state.iter().map(|&x| state_bin(x, state_bins).to_string()).collect();
        let history = if history.is_empty() { "none".to_owned() } else { history.join(" , ") };
        let text =
            format!("task : {instruction} ; history : {history} ; state : {} ; subtask :", bins.join(" "));
        let mut ids = vec![self.bos];
        ids.extend(self.encode(&text)?);
        Ok(ids)
    }

    /// A command's ids followed by `<eos>`, the planner's training target.
    pub fn command(&self, command: &str) -> Result<Vec<u32>, ModelError> {
        let mut ids = self.encode(command)?;
        ids.push(self.eos);
        Ok(ids)
    }

    fn error(&self, e: tokenizers::Error) -> ModelError {
        ModelError::Tokenizer { path: self.source.clone(), message: e.to_string() }
    }
}

/// Words the prompt template itself uses.
const PROMPT_WORDS: &[&str] = &["task : history : state : subtask : none ; ,"];

/// Bin of `x ∈ [-1, 1]` among `bins` equal bins (values outside are clamped).
pub fn state_bin(x: f32, bins: usize) -> usize {
    let unit = ((x.clamp(-1.0, 1.0) + 1.0) / 2.0) as f64;
    ((unit * bins as f64) as usize).min(bins - 1)
}

/// Splits like the `Whitespace` pre-tokenizer: runs of word characters, runs of
/// other non-space characters.
fn split_words(text: &str) -> Vec<String> {
    let mut words = Vec::new();
    let mut current = String::new();
    let mut current_is_word = false;
    for ch in text.chars() {
        if ch.is_whitespace() {
            if !current.is_empty() {
                words.push(std::mem::take(&mut current));
            }
            continue;
        }
        let is_word = ch.is_alphanumeric() || ch == '_';
        if !current.is_empty() && is_word != current_is_word {
            words.push(std::mem::take(&mut current));
        }
        current_is_word = is_word;
        current.push(ch);
    }
    if !current.is_empty() {
        words.push(current);
    }
    words
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn word_level_round_trip_through_a_file() {
        let tokenizer =
            CommandTokenizer::build_word_level(["Pick up the red cube", "open the top drawer."], 8).unwrap();
        assert_eq!((tokenizer.pad, tokenizer.eos, tokenizer.bos), (0, 1, 2));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokenizer.json");
        tokenizer.save(&path).unwrap();
        let loaded = CommandTokenizer::from_file(&path).unwrap();
        let ids = loaded.command("Open the top drawer").unwrap();
        assert_eq!(*ids.last().unwrap(), loaded.eos);
        assert_eq!(loaded.decode(&ids).unwrap(), "open the top drawer");
        let prompt = loaded
            .prompt("pick up the red cube", &["open the top drawer".into()], &[-1.0, 0.99, 0.0], 8)
            .unwrap();
        assert_eq!(prompt[0], loaded.bos);
        assert_eq!(
            loaded.decode(&prompt).unwrap(),
            "task : pick up the red cube ; history : open the top drawer ; state : 0 7 4 ; subtask :"
        );
        assert!(!loaded.encode("zebra").unwrap().is_empty(), "unknown words map to <unk>");
    }

    #[test]
    fn state_bins_cover_the_range() {
        assert_eq!(state_bin(-1.0, 256), 0);
        assert_eq!(state_bin(1.0, 256), 255);
        assert_eq!(state_bin(0.0, 256), 128);
        assert_eq!(state_bin(-3.0, 4), 0);
        assert_eq!(state_bin(f32::NAN, 4), 0, "NaN lands in the first bin, not out of range");
    }
}
