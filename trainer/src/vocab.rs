//! The SPM (`llama`-type) vocabulary of `aerodpo-tiny` and its chat template.
//!
//! The vocabulary is built by code, deterministically: the control tokens of the
//! ChatML template (single tokens, as in Qwen), the 256 byte tokens `<0x00>`..`<0xFF>`
//! (so any text tokenizes, unknown characters fall back to bytes), every printable
//! ASCII character, and every prefix of each word of the prompt vocabulary, with and
//! without the SPM space marker `▁`. Digits stay single tokens and no token joins
//! `▁` with a digit, so an action `FF DD YY` is always the eight tokens
//! `F F ▁ D D ▁ Y Y` (and ` LAND` is `▁LAND`).
//!
//! Token ids are never computed here at run time: both the trainer and the runtime
//! ask llama.cpp (see [`crate::llama`]), this module only writes the vocabulary.

use candle_core::quantized::gguf_file::Value;

/// The SPM space marker.
pub const SPACE: char = '\u{2581}';
/// Unknown-token piece (id 0).
pub const UNK: &str = "<unk>";
/// End-of-text / padding control token (id 1).
pub const ENDOFTEXT: &str = "<|endoftext|>";
/// Start of a chat turn (id 2).
pub const IM_START: &str = "<|im_start|>";
/// End of a chat turn, also the end-of-generation token (id 3).
pub const IM_END: &str = "<|im_end|>";

/// The chat template written to `tokenizer.chat_template`: ChatML, which
/// llama.cpp's `llama_chat_apply_template` recognises by `<|im_start|>` and renders
/// as `<|im_start|>{role}\n{content}<|im_end|>\n` … `<|im_start|>assistant\n`,
/// the same user-turn shape as Qwen3-VL's template.
pub const CHAT_TEMPLATE: &str = "{% for message in messages %}{{'<|im_start|>' + message['role'] + '\\n' + \
message['content'] + '<|im_end|>' + '\\n'}}{% endfor %}{% if add_generation_prompt %}{{ '<|im_start|>assistant\\n' }}{% endif %}";

/// llama.cpp token types (`llama_token_type`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(i32)]
pub enum TokenType {
    /// Ordinary piece.
    Normal = 1,
    /// The unknown token.
    Unknown = 2,
    /// Control token (never produced from plain text; `parse_special` matches it).
    Control = 3,
    /// Byte fallback token `<0xXX>`.
    Byte = 6,
}

/// Words of the prompt template, the chat roles and the object descriptions.
const WORDS: &[&str] = &[
    // Template and roles.
    "Fly",
    "straight",
    "ahead",
    "forward-right",
    "forward-left",
    "to",
    "your",
    "right",
    "left",
    "rear",
    "and",
    "find",
    "the",
    "target.",
    "target",
    "Action:",
    "user",
    "assistant",
    "system",
    "LAND", // Descriptions.
    "a",
    "an",
    "of",
    "on",
    "in",
    "at",
    "by",
    "near",
    "next",
    "beside",
    "behind",
    "under",
    "above",
    "over",
    "between",
    "with",
    "top",
    "side",
    "corner",
    "center",
    "middle",
    "red",
    "green",
    "blue",
    "yellow",
    "white",
    "black",
    "grey",
    "gray",
    "orange",
    "purple",
    "brown",
    "pink",
    "bright",
    "dark",
    "light",
    "striped",
    "small",
    "large",
    "big",
    "tall",
    "short",
    "round",
    "square",
    "flat",
    "cylindrical",
    "spherical",
    "cubic",
    "wooden",
    "metal",
    "glass",
    "concrete",
    "brick",
    "stone",
    "water",
    "tank",
    "tower",
    "antenna",
    "roof",
    "rooftop",
    "building",
    "house",
    "car",
    "truck",
    "bus",
    "van",
    "tree",
    "sign",
    "pole",
    "lamp",
    "street",
    "road",
    "parking",
    "lot",
    "bridge",
    "park",
    "statue",
    "fountain",
    "cube",
    "box",
    "sphere",
    "ball",
    "cylinder",
    "cone",
    "pyramid",
    "crate",
    "barrel",
    "container",
    "chimney",
    "billboard",
    "dome",
    "flag",
    "bench",
    "umbrella",
    "tent",
    "kiosk",
    "shed",
    "garage",
    "wall",
    "fence",
    "gate",
    "door",
    "window",
    "cross",
    "marker",
    "landing",
    "pad",
    "helipad",
    "object",
    "block",
    "plaza",
    "yard",
    "court",
    "field",
    "pillar",
    "column",
    "post",
    "mast",
    "chair",
    "table",
];

/// One vocabulary entry.
#[derive(Debug, Clone, PartialEq)]
pub struct Piece {
    /// The piece text (SPM form: spaces as `▁`).
    pub text: String,
    /// Merge score (higher merges first).
    pub score: f32,
    /// Token type.
    pub kind: TokenType,
}

/// The whole vocabulary, in id order.
pub fn pieces() -> Vec<Piece> {
    let mut out: Vec<Piece> = Vec::new();
    let mut seen = std::collections::HashSet::new();
    let mut push = |out: &mut Vec<Piece>, text: String, score: f32, kind: TokenType| {
        if seen.insert(text.clone()) {
            out.push(Piece { text, score, kind });
        }
    };
    push(&mut out, UNK.into(), 0.0, TokenType::Unknown);
    for s in [ENDOFTEXT, IM_START, IM_END] {
        push(&mut out, s.into(), 0.0, TokenType::Control);
    }
    for b in 0..=255u8 {
        push(&mut out, format!("<0x{b:02X}>"), 0.0, TokenType::Byte);
    }
    push(&mut out, SPACE.to_string(), 1.0, TokenType::Normal);
    for c in 33u8..=126 {
        push(&mut out, (c as char).to_string(), 1.0, TokenType::Normal);
    }
    for w in WORDS {
        for form in [format!("{SPACE}{w}"), w.to_string()] {
            let chars: Vec<char> = form.chars().collect();
            for n in 2..=chars.len() {
                let p: String = chars[..n].iter().collect();
                debug_assert!(!p.chars().any(|c| c.is_ascii_digit()));
                push(&mut out, p, n as f32, TokenType::Normal);
            }
        }
    }
    out
}

/// Id of [`ENDOFTEXT`] (also BOS and padding; BOS is never added).
pub const ENDOFTEXT_ID: u32 = 1;
/// Id of [`IM_END`] (EOS / end of generation).
pub const IM_END_ID: u32 = 3;
/// Id of [`UNK`].
pub const UNK_ID: u32 = 0;

/// The `tokenizer.*` GGUF metadata of the vocabulary.
pub fn gguf_metadata() -> Vec<(String, Value)> {
    let p = pieces();
    vec![
        ("tokenizer.ggml.model".into(), Value::String("llama".into())),
        ("tokenizer.ggml.tokens".into(), Value::Array(p.iter().map(|x| Value::String(x.text.clone())).collect())),
        ("tokenizer.ggml.scores".into(), Value::Array(p.iter().map(|x| Value::F32(x.score)).collect())),
        ("tokenizer.ggml.token_type".into(), Value::Array(p.iter().map(|x| Value::I32(x.kind as i32)).collect())),
        ("tokenizer.ggml.bos_token_id".into(), Value::U32(ENDOFTEXT_ID)),
        ("tokenizer.ggml.eos_token_id".into(), Value::U32(IM_END_ID)),
        ("tokenizer.ggml.unknown_token_id".into(), Value::U32(UNK_ID)),
        ("tokenizer.ggml.padding_token_id".into(), Value::U32(ENDOFTEXT_ID)),
        ("tokenizer.ggml.add_bos_token".into(), Value::Bool(false)),
        ("tokenizer.ggml.add_eos_token".into(), Value::Bool(false)),
        // No `▁` after control tokens: text after `<|im_start|>` or the image starts as written.
        ("tokenizer.ggml.add_space_prefix".into(), Value::Bool(false)),
        ("tokenizer.chat_template".into(), Value::String(CHAT_TEMPLATE.into())),
    ]
}

/// Number of tokens in the vocabulary.
pub fn vocab_size() -> usize {
    pieces().len()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_is_fixed() {
        let p = pieces();
        assert_eq!(p[UNK_ID as usize].text, UNK);
        assert_eq!(p[ENDOFTEXT_ID as usize].text, ENDOFTEXT);
        assert_eq!(p[2].text, IM_START);
        assert_eq!(p[IM_END_ID as usize].text, IM_END);
        assert_eq!(p[4].text, "<0x00>");
        assert_eq!(p[259].text, "<0xFF>");
        assert!(p.iter().filter(|x| x.kind == TokenType::Byte).count() == 256);
        // No piece mixes the space marker with a digit, and digits are single tokens.
        for x in p.iter().filter(|x| x.kind == TokenType::Normal) {
            let digits = x.text.chars().filter(|c| c.is_ascii_digit()).count();
            assert!(digits == 0 || x.text.chars().count() == 1, "{}", x.text);
        }
        assert!(p.iter().any(|x| x.text == format!("{SPACE}LAND")));
        // Unique.
        let set: std::collections::HashSet<_> = p.iter().map(|x| &x.text).collect();
        assert_eq!(set.len(), p.len());
    }
}
