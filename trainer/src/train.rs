//! Training-side batching and the action loss (behaviour cloning on the action
//! tokens only), the pieces SFT and DPO build on.

use crate::infer::InferError;
use crate::llama::{Observation, Tokenizer};
use crate::model::TinyVla;
use aerodpo_core::UserTurn;
use candle_core::{Device, Tensor, D};

/// A batch of observations with target action texts, laid out as
/// `prefix · image · suffix · action · <|im_end|> · padding`.
#[derive(Debug, Clone)]
pub struct ActionBatch {
    /// `(B, 3, S, S)` normalised pixels.
    pub pixels: Tensor,
    /// `(B, Lp)` tokens before the image (as long for every sample; see [`PrefixGroups`]).
    pub prefix: Tensor,
    /// `(B, Ls)` tokens after the image, right-padded.
    pub suffix: Tensor,
    /// Flat row indices into `(B·L)` hidden states whose next token is an action token.
    pub rows: Tensor,
    /// The action tokens those rows predict.
    pub targets: Tensor,
    /// Action tokens per sample (to split `rows` per sample for DPO).
    pub lengths: Vec<usize>,
    /// `(B,)` flat row index of each sample's answer position: the row that
    /// predicts its first action token (the end of the prompt).
    pub answer_rows: Tensor,
}

/// A batch needs one action per observation, and at least one of each.
fn check_pairs(obs: &[Observation], actions: &[String]) -> Result<(), InferError> {
    if obs.len() != actions.len() || obs.is_empty() {
        return Err(InferError::Batch(format!("{} observations and {} actions", obs.len(), actions.len())));
    }
    Ok(())
}

impl ActionBatch {
    /// Builds a batch; `actions[i]` is the action text of `obs[i]` (e.g. `"49 49 60"`).
    pub fn new(
        model: &TinyVla,
        tok: &Tokenizer,
        obs: &[Observation],
        actions: &[String],
        dev: &Device,
    ) -> Result<Self, InferError> {
        check_pairs(obs, actions)?;
        let cfg = model.config();
        let s = cfg.vision.image_size;
        let n_img = cfg.image_tokens();
        let mut px = Vec::with_capacity(obs.len() * 3 * s * s);
        let mut prefixes: Vec<u32> = Vec::new();
        let mut lp: Option<usize> = None;
        let mut suffixes = Vec::with_capacity(obs.len());
        let mut spans = Vec::with_capacity(obs.len());
        for (o, a) in obs.iter().zip(actions) {
            px.extend(crate::mosaic::preprocess(cfg, &o.rgb, o.width, o.height)?);
            let p = tok.prompt_tokens(&UserTurn::new(o.hint, &o.description)?)?;
            if lp.is_some_and(|l| l != p.prefix.len()) {
                return Err(InferError::Batch("the prompt before the image has different lengths in one batch".into()));
            }
            // Targets must be valid action texts (the grammar's language).
            a.parse::<aerodpo_core::Decision>()
                .map_err(|e| InferError::Batch(format!("target action {a:?} is not a valid action text: {e}")))?;
            let act = tok.action_tokens(a);
            let start = p.suffix.len();
            let mut sfx = p.suffix;
            sfx.extend_from_slice(&act);
            spans.push((start, act));
            suffixes.push(sfx);
            lp = Some(p.prefix.len());
            prefixes.extend_from_slice(&p.prefix);
        }
        let lp = lp.unwrap_or(0);
        let ls = suffixes.iter().map(|x| x.len()).max().unwrap_or(0);
        let total = lp + n_img + ls;
        let mut rows = Vec::new();
        let mut targets = Vec::new();
        let mut lengths = Vec::new();
        let mut answer_rows = Vec::with_capacity(spans.len());
        for (b, (start, act)) in spans.iter().enumerate() {
            let base = b * total + lp + n_img + start;
            answer_rows.push((base - 1) as u32);
            for (k, &t) in act.iter().enumerate() {
                rows.push((base + k - 1) as u32);
                targets.push(t);
            }
            lengths.push(act.len());
        }
        let pad = crate::vocab::ENDOFTEXT_ID;
        let suffix: Vec<u32> =
            suffixes.iter().flat_map(|x| x.iter().copied().chain(std::iter::repeat_n(pad, ls - x.len()))).collect();
        let bsz = obs.len();
        Ok(Self {
            pixels: Tensor::from_vec(px, (bsz, 3, s, s), dev)?,
            prefix: Tensor::from_vec(prefixes, (bsz, lp), dev)?,
            suffix: Tensor::from_vec(suffix, (bsz, ls), dev)?,
            rows: Tensor::new(rows.as_slice(), dev)?,
            targets: Tensor::new(targets.as_slice(), dev)?,
            lengths,
            answer_rows: Tensor::new(answer_rows.as_slice(), dev)?,
        })
    }
}

/// The samples of one step as batches whose prompts before the image have one
/// length each (one batch when they all do: the image-first contract's prompt
/// before the image is the constant template head; with the instruction first
/// it varies). `groups[k]` lists the positions in `obs` of batch `k`'s samples.
pub struct PrefixGroups {
    /// The batches.
    pub batches: Vec<ActionBatch>,
    /// Positions in the input of each batch's samples.
    pub groups: Vec<Vec<usize>>,
}

impl PrefixGroups {
    /// Groups `obs` (with target `actions`) by the length of their prompt before the image.
    pub fn new(
        model: &TinyVla,
        tok: &Tokenizer,
        obs: &[Observation],
        actions: &[String],
        dev: &Device,
    ) -> Result<Self, InferError> {
        check_pairs(obs, actions)?;
        let mut by_len: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
        for (i, o) in obs.iter().enumerate() {
            let n = tok.prompt_tokens(&UserTurn::new(o.hint, &o.description)?)?.prefix.len();
            by_len.entry(n).or_default().push(i);
        }
        let mut batches = Vec::with_capacity(by_len.len());
        let mut groups = Vec::with_capacity(by_len.len());
        for (_, g) in by_len {
            let o: Vec<Observation> = g.iter().map(|&i| obs[i].clone()).collect();
            let a: Vec<String> = g.iter().map(|&i| actions[i].clone()).collect();
            batches.push(ActionBatch::new(model, tok, &o, &a, dev)?);
            groups.push(g);
        }
        Ok(PrefixGroups { batches, groups })
    }

    /// The mean NLL of all the action tokens of all the batches (differentiable;
    /// with one batch exactly [`action_loss`]).
    pub fn action_loss(&self, model: &TinyVla) -> candle_core::Result<Tensor> {
        if let [b] = self.batches.as_slice() {
            return action_loss(model, b);
        }
        let mut total: Option<Tensor> = None;
        let mut n = 0usize;
        for b in &self.batches {
            let k = b.targets.dim(0)?;
            let l = (action_loss(model, b)? * k as f64)?;
            total = Some(match total {
                None => l,
                Some(t) => (t + l)?,
            });
            n += k;
        }
        match total {
            Some(t) => t / n.max(1) as f64,
            None => candle_core::bail!("no batch"),
        }
    }

    /// [`action_logps`] of every sample, in the input's order.
    pub fn action_logps(&self, model: &TinyVla) -> candle_core::Result<Vec<f32>> {
        let n: usize = self.groups.iter().map(Vec::len).sum();
        let mut out = vec![0f32; n];
        for (b, g) in self.batches.iter().zip(&self.groups) {
            for (&i, v) in g.iter().zip(action_logps(model, b)?.to_vec1::<f32>()?) {
                out[i] = v;
            }
        }
        Ok(out)
    }
}

/// Logits `(R, V)` at the batch's action rows.
pub fn action_logits(model: &TinyVla, batch: &ActionBatch) -> candle_core::Result<Tensor> {
    let h = model.hidden(&batch.pixels, &batch.prefix, &batch.suffix)?;
    let (b, l, d) = h.dims3()?;
    let rows = h.reshape((b * l, d))?.index_select(&batch.rows, 0)?;
    model.text.logits(&rows)
}

/// Mean negative log-likelihood of the action tokens (differentiable).
pub fn action_loss(model: &TinyVla, batch: &ActionBatch) -> candle_core::Result<Tensor> {
    nll(&action_logits(model, batch)?, &batch.targets)
}

fn nll(logits: &Tensor, targets: &Tensor) -> candle_core::Result<Tensor> {
    let logp = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    logp.gather(&targets.unsqueeze(1)?, 1)?.mean_all()?.neg()
}

/// What one forward pass of a batch gives the training-only heads.
pub struct LossParts {
    /// [`action_loss`].
    pub loss: Tensor,
    /// The decoder's final hidden state at each sample's answer position, `(B, D)`.
    pub answer: Tensor,
    /// The image embeddings the decoder read, `(B, N, D)`.
    pub image: Tensor,
}

/// [`action_loss`], the answer states and the image embeddings of one forward pass (differentiable).
pub fn action_loss_parts(model: &TinyVla, batch: &ActionBatch) -> candle_core::Result<LossParts> {
    let (h, image) = model.hidden_and_image(&batch.pixels, &batch.prefix, &batch.suffix)?;
    let (b, l, d) = h.dims3()?;
    let flat = h.reshape((b * l, d))?;
    let loss = nll(&model.text.logits(&flat.index_select(&batch.rows, 0)?)?, &batch.targets)?;
    Ok(LossParts { loss, answer: flat.index_select(&batch.answer_rows, 0)?, image })
}

/// Summed log-probability of each sample's action tokens, `(B,)` (differentiable):
/// the sequence score DPO compares between chosen and rejected actions.
pub fn action_logps(model: &TinyVla, batch: &ActionBatch) -> candle_core::Result<Tensor> {
    let logits = action_logits(model, batch)?;
    let logp = candle_nn::ops::log_softmax(&logits, D::Minus1)?;
    let picked = logp.gather(&batch.targets.unsqueeze(1)?, 1)?; // (R, 1)
                                                                // (B, R) indicator of which rows belong to which sample.
    let r: usize = batch.lengths.iter().sum();
    let mut m = vec![0f32; batch.lengths.len() * r];
    let mut off = 0;
    for (b, &n) in batch.lengths.iter().enumerate() {
        for k in off..off + n {
            m[b * r + k] = 1.0;
        }
        off += n;
    }
    let m = Tensor::from_vec(m, (batch.lengths.len(), r), picked.device())?;
    m.matmul(&picked)?.squeeze(1)
}

/// The share of `samples` (observation, index of its answer) whose answer
/// scores highest among all of `task`'s answers ([`crate::obs::SquareTask`]).
pub fn cell_accuracy(
    model: &TinyVla,
    tok: &Tokenizer,
    task: &crate::obs::SquareTask,
    samples: &[(Observation, usize)],
    dev: &Device,
) -> Result<f64, InferError> {
    let answers = task.answers();
    let mut right = 0usize;
    for (o, want) in samples {
        let b = ActionBatch::new(model, tok, &vec![o.clone(); answers.len()], &answers, dev)?;
        let lp = action_logps(model, &b)?.to_vec1::<f32>()?;
        let best = (0..lp.len()).max_by(|&i, &j| lp[i].total_cmp(&lp[j]));
        right += usize::from(best == Some(*want));
    }
    Ok(right as f64 / samples.len().max(1) as f64)
}
