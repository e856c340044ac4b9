//! Instruction tokenisation through the `tokenizers` crate.
//!
//! * Paper preset: LLaMA-2's `tokenizer.json` with OpenVLA's prompt
//!   `In: What action should the robot take to {instruction.lower()}?\nOut:` (BOS added by the
//!   tokenizer's post-processor, then token 29871 appended as OpenVLA does before the actions).
//! * Small preset: a word-level tokenizer whose vocabulary is the words of the dataset's prompts,
//!   saved as a `tokenizer.json` that the `tokenizers` crate loads back.

use anyhow::{anyhow, Context, Result};
use std::path::Path;
use tokenizers::models::wordlevel::{WordLevel, WordLevelTrainer};
use tokenizers::normalizers::utils::Lowercase;
use tokenizers::pre_tokenizers::whitespace::Whitespace;
use tokenizers::processors::template::TemplateProcessing;
use tokenizers::{AddedToken, Tokenizer};

/// OpenVLA's prompt (`{instruction}` is replaced by the lower-cased instruction).
pub const OPENVLA_PROMPT: &str = "In: What action should the robot take to {instruction}?\nOut:";
/// LLaMA-2 token OpenVLA appends after the prompt (`"▁"`).
pub const OPENVLA_SUFFIX_TOKEN: u32 = 29871;
/// LLaMA-2 pad id in OpenVLA's vocabulary (32000 + 64 padding).
pub const OPENVLA_PAD_ID: u32 = 32000;
/// Special tokens of the word-level tokenizer (ids 0..4).
pub const WORD_SPECIALS: [&str; 4] = ["[PAD]", "[UNK]", "[BOS]", "[EOS]"];
/// The tokens that open a prompt, looked up in this order: the word-level tokenizer's `[BOS]`,
/// LLaMA-2's `<s>`.
pub const BOS_TOKENS: [&str; 2] = ["[BOS]", "<s>"];

/// A tokenizer plus the prompt that wraps each instruction.
#[derive(Clone)]
pub struct PromptTokenizer {
    tok: Tokenizer,
    template: String,
    append_ids: Vec<u32>,
    pad_id: u32,
}

impl std::fmt::Debug for PromptTokenizer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PromptTokenizer")
            .field("template", &self.template)
            .field("pad_id", &self.pad_id)
            .finish()
    }
}

/// OpenVLA's prompt for an instruction.
pub fn openvla_prompt(instruction: &str) -> String {
    OPENVLA_PROMPT.replace("{instruction}", &instruction.to_lowercase())
}

impl PromptTokenizer {
    pub fn new(tok: Tokenizer, template: &str, append_ids: Vec<u32>, pad_id: u32) -> Self {
        Self {
            tok,
            template: template.into(),
            append_ids,
            pad_id,
        }
    }

    /// Any `tokenizer.json`.
    pub fn from_file(
        path: impl AsRef<Path>,
        template: &str,
        append_ids: Vec<u32>,
        pad_id: u32,
    ) -> Result<Self> {
        let path = path.as_ref();
        let tok = Tokenizer::from_file(path)
            .map_err(|e| anyhow!("cannot load tokenizer {}: {e}", path.display()))?;
        Ok(Self::new(tok, template, append_ids, pad_id))
    }

    /// The paper preset: LLaMA-2's `tokenizer.json` with OpenVLA's prompt.
    pub fn openvla(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_file(
            path,
            OPENVLA_PROMPT,
            vec![OPENVLA_SUFFIX_TOKEN],
            OPENVLA_PAD_ID,
        )
    }

    /// The small preset: a word-level tokenizer saved at `path` by [`build_word_level`].
    pub fn word_level(path: impl AsRef<Path>) -> Result<Self> {
        Self::from_file(path, OPENVLA_PROMPT, Vec::new(), 0)
    }

    /// The prompt tokenizer of a run or checkpoint of `preset`: the word-level one
    /// ([`Self::word_level`]) for the small preset, LLaMA-2's with OpenVLA's prompt
    /// ([`Self::openvla`]) otherwise. Training writes `path` and serving reads it back
    /// through this one rule.
    pub fn for_preset(path: impl AsRef<Path>, preset: &str) -> Result<Self> {
        if preset == "small" {
            Self::word_level(path)
        } else {
            Self::openvla(path)
        }
    }

    /// The BOS id of the prompts: the first of [`BOS_TOKENS`] in the vocabulary, else
    /// `config_bos` (the model config's `bos_token_id`). The single source of the id: the data
    /// set-up writes it into the config, the policy runtime and the RL stage read it back from
    /// a checkpoint's `tokenizer.json` with this function.
    pub fn bos_id_or(&self, config_bos: u32) -> u32 {
        BOS_TOKENS
            .iter()
            .find_map(|t| self.tok.token_to_id(t))
            .unwrap_or(config_bos)
    }

    pub fn pad_id(&self) -> u32 {
        self.pad_id
    }

    pub fn set_pad_id(&mut self, pad: u32) {
        self.pad_id = pad;
    }

    pub fn vocab_size(&self) -> usize {
        self.tok.get_vocab_size(true)
    }

    pub fn inner(&self) -> &Tokenizer {
        &self.tok
    }

    /// Token ids of the prompt for `instruction` (special tokens added by the tokenizer).
    pub fn encode(&self, instruction: &str) -> Result<Vec<u32>> {
        let prompt = self
            .template
            .replace("{instruction}", &instruction.to_lowercase());
        let enc = self
            .tok
            .encode(prompt.as_str(), true)
            .map_err(|e| anyhow!("tokenising {prompt:?}: {e}"))?;
        let mut ids = enc.get_ids().to_vec();
        for &a in &self.append_ids {
            if ids.last() != Some(&a) {
                ids.push(a);
            }
        }
        Ok(ids)
    }
}

/// Build a word-level tokenizer over the words of `tasks` wrapped in `template` (lower-cased;
/// words split like `\w+|[^\w\s]+`), with `[PAD]=0 [UNK]=1 [BOS]=2 [EOS]=3` and a BOS
/// post-processor, and save it as `path` (a `tokenizer.json`).
pub fn build_word_level(
    tasks: &[String],
    template: &str,
    path: impl AsRef<Path>,
) -> Result<Tokenizer> {
    let path = path.as_ref();
    let model = WordLevel::builder()
        .unk_token("[UNK]".into())
        .build()
        .map_err(|e| anyhow!("word-level model: {e}"))?;
    let mut tok = Tokenizer::new(model);
    tok.with_normalizer(Some(Lowercase));
    tok.with_pre_tokenizer(Some(Whitespace {}));
    let mut trainer: tokenizers::models::TrainerWrapper = WordLevelTrainer::builder()
        .min_frequency(0)
        .vocab_size(1 << 20)
        .show_progress(false)
        .special_tokens(
            WORD_SPECIALS
                .iter()
                .map(|s| AddedToken::from(s.to_string(), true))
                .collect(),
        )
        .build()
        .map_err(|e| anyhow!("word-level trainer: {e}"))?
        .into();
    let prompts: Vec<String> = tasks
        .iter()
        .map(|t| template.replace("{instruction}", &t.to_lowercase()))
        .collect();
    tok.train(&mut trainer, prompts.iter())
        .map_err(|e| anyhow!("word-level training: {e}"))?;
    let post = TemplateProcessing::builder()
        .try_single("[BOS] $A")
        .map_err(|e| anyhow!("template: {e}"))?
        .special_tokens(vec![("[BOS]", 2)])
        .build()
        .map_err(|e| anyhow!("template: {e}"))?;
    tok.with_post_processor(Some(post));
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).with_context(|| format!("cannot create {}", d.display()))?;
    }
    tok.save(path, true)
        .map_err(|e| anyhow!("cannot save tokenizer {}: {e}", path.display()))?;
    Ok(tok)
}

/// Pad id-lists to a common length: `(ids [B * L], lengths [B], L)`.
pub fn pad_batch(
    seqs: &[Vec<u32>],
    pad_id: u32,
    max_len: Option<usize>,
) -> (Vec<u32>, Vec<u32>, usize) {
    let l = seqs.iter().map(|s| s.len()).max().unwrap_or(0);
    let l = max_len.map_or(l, |m| l.min(m));
    let mut ids = Vec::with_capacity(seqs.len() * l);
    let mut lens = Vec::with_capacity(seqs.len());
    for s in seqs {
        let n = s.len().min(l);
        ids.extend_from_slice(&s[..n]);
        ids.extend(std::iter::repeat_n(pad_id, l - n));
        lens.push(n as u32);
    }
    (ids, lens, l)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn word_level_round_trips_through_tokenizer_json() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokenizer.json");
        let tasks = vec![
            "Pick up the red block".to_string(),
            "open the drawer".to_string(),
        ];
        let built = build_word_level(&tasks, OPENVLA_PROMPT, &path).unwrap();
        let tok = PromptTokenizer::word_level(&path).unwrap();
        let ids = tok.encode("Open the DRAWER").unwrap();
        assert_eq!(ids[0], 2, "BOS first");
        assert!(!ids.contains(&1), "no unknown words: {ids:?}");
        let direct = built
            .encode(openvla_prompt("open the drawer").as_str(), true)
            .unwrap();
        assert_eq!(ids, direct.get_ids());
        // "in : what action should the robot take to open the drawer ? out :" + BOS
        assert_eq!(ids.len(), 1 + 15);
        let unk = tok.encode("fly away").unwrap();
        assert!(unk.contains(&1));
        assert_eq!(tok.inner().id_to_token(0).as_deref(), Some("[PAD]"));
        // The BOS id comes from the vocabulary, not from the fallback.
        assert_eq!(tok.bos_id_or(1), 2);
        let small = PromptTokenizer::for_preset(&path, "small").unwrap();
        assert_eq!((small.bos_id_or(9), small.pad_id()), (2, 0));
    }

    #[test]
    fn bos_falls_back_to_the_config() {
        let json = r#"{"version":"1.0","truncation":null,"padding":null,"added_tokens":[],
            "normalizer":null,"pre_tokenizer":null,"post_processor":null,"decoder":null,
            "model":{"type":"WordLevel","vocab":{"go":0},"unk_token":"go"}}"#;
        let bare: Tokenizer = json.parse().unwrap();
        let p = PromptTokenizer::new(bare, "{instruction}", vec![], 0);
        assert_eq!(p.bos_id_or(7), 7);
    }

    #[test]
    fn appended_suffix_token_like_openvla() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("tokenizer.json");
        let tok = build_word_level(&["stack the cups".to_string()], OPENVLA_PROMPT, &path).unwrap();
        let p = PromptTokenizer::new(tok, OPENVLA_PROMPT, vec![99], 7);
        let ids = p.encode("Stack the CUPS").unwrap();
        assert_eq!(*ids.last().unwrap(), 99);
        assert_eq!(ids.iter().filter(|&&i| i == 99).count(), 1);
        assert_eq!(p.pad_id(), 7);
        assert_eq!(
            openvla_prompt("Stack the CUPS"),
            "In: What action should the robot take to stack the cups?\nOut:"
        );
    }

    #[test]
    fn missing_tokenizer_names_file() {
        let err = PromptTokenizer::openvla("/nonexistent/tokenizer.json").unwrap_err();
        assert!(format!("{err:#}").contains("/nonexistent/tokenizer.json"));
    }

    #[test]
    fn padding() {
        let (ids, lens, l) = pad_batch(&[vec![5, 6, 7], vec![8]], 0, None);
        assert_eq!(l, 3);
        assert_eq!(ids, vec![5, 6, 7, 8, 0, 0]);
        assert_eq!(lens, vec![3, 1]);
    }
}
