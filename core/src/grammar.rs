//! The action grammar in GBNF (llama.cpp's grammar format) and a small GBNF
//! interpreter used to prove that the grammar's language is exactly the set of
//! texts [`Decision::parse`](crate::Decision::parse) accepts.
//!
//! The interpreter understands the subset of GBNF the project writes: rules
//! `name ::= alternatives`, `|`, sequences, string literals with `\\`, `\"`,
//! `\n` escapes, character classes `[a-z0-9]` (with `^` negation), groups `( )`,
//! rule references and the `?`, `*`, `+` repetitions. `#` starts a comment.

use std::collections::BTreeMap;

/// The GBNF grammar of action texts: `FF DD YY` with bins `00..=98` and an
/// optional ` LAND`. Start symbol [`ACTION_GBNF_ROOT`]. Written out from the
/// action language's constants ([`crate::action_text`]), so the grammar
/// llama.cpp runs, the parser and the prefix automaton have one definition.
pub fn action_gbnf() -> &'static str {
    use crate::action_text::{BIN_MAX, HIGH_MAX, LAND_SUFFIX, LOW_MAX_AFTER_HIGH_MAX};
    const _: () = assert!(HIGH_MAX >= 1 && HIGH_MAX <= 9, "bins have two digits");
    static G: std::sync::OnceLock<String> = std::sync::OnceLock::new();
    G.get_or_init(|| {
        format!(
            "# AeroVLA action text: three two-digit bins 00..{BIN_MAX}, optionally {LAND_SUFFIX:?}.\n\
             root ::= bin \" \" bin \" \" bin land?\n\
             bin  ::= [0-{}] [0-9] | \"{HIGH_MAX}\" [0-{LOW_MAX_AFTER_HIGH_MAX}]\n\
             land ::= {LAND_SUFFIX:?}\n",
            HIGH_MAX - 1
        )
    })
}

/// The start symbol of [`action_gbnf`].
pub const ACTION_GBNF_ROOT: &str = "root";

/// A parsed GBNF grammar.
#[derive(Debug, Clone)]
pub struct Grammar {
    rules: BTreeMap<String, Expr>,
}

#[derive(Debug, Clone)]
enum Expr {
    Alt(Vec<Expr>),
    Seq(Vec<Expr>),
    Lit(Vec<char>),
    Class { negated: bool, ranges: Vec<(char, char)> },
    Ref(String),
    Opt(Box<Expr>),
    Star(Box<Expr>),
    Plus(Box<Expr>),
}

/// Why a GBNF text could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GbnfError {
    /// A syntax error at a character offset.
    #[error("GBNF syntax error at character {at}: {what}")]
    Syntax {
        /// Character offset.
        at: usize,
        /// What was wrong.
        what: String,
    },
    /// A rule refers to a rule that is not defined.
    #[error("GBNF rule {0:?} is referenced but never defined")]
    Undefined(String),
    /// The start rule is missing.
    #[error("GBNF has no start rule {0:?}")]
    NoStart(String),
}

struct Reader {
    s: Vec<char>,
    i: usize,
}

impl Reader {
    fn err(&self, what: impl Into<String>) -> GbnfError {
        GbnfError::Syntax { at: self.i, what: what.into() }
    }
    fn peek(&self) -> Option<char> {
        self.s.get(self.i).copied()
    }
    /// Skips spaces, tabs and comments; newlines only when `newlines`.
    fn ws(&mut self, newlines: bool) {
        while let Some(c) = self.peek() {
            if c == '#' {
                while let Some(c) = self.peek() {
                    if c == '\n' {
                        break;
                    }
                    self.i += 1;
                }
            } else if c == ' ' || c == '\t' || c == '\r' || (newlines && c == '\n') {
                self.i += 1;
            } else {
                break;
            }
        }
    }
    fn name(&mut self) -> Option<String> {
        let st = self.i;
        while let Some(c) = self.peek() {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                self.i += 1;
            } else {
                break;
            }
        }
        (self.i > st).then(|| self.s[st..self.i].iter().collect())
    }
    fn escaped(&mut self) -> Result<char, GbnfError> {
        let c = self.peek().ok_or_else(|| self.err("unterminated escape"))?;
        self.i += 1;
        Ok(match c {
            'n' => '\n',
            't' => '\t',
            'r' => '\r',
            '\\' | '"' | ']' | '[' | '-' => c,
            _ => return Err(self.err(format!("unknown escape \\{c}"))),
        })
    }
    fn alternatives(&mut self, nested: bool) -> Result<Expr, GbnfError> {
        let mut alts = vec![self.sequence(nested)?];
        loop {
            self.ws(nested);
            if self.peek() == Some('|') {
                self.i += 1;
                self.ws(true);
                alts.push(self.sequence(nested)?);
            } else {
                break;
            }
        }
        Ok(if alts.len() == 1 { alts.pop().unwrap_or(Expr::Seq(vec![])) } else { Expr::Alt(alts) })
    }
    fn sequence(&mut self, nested: bool) -> Result<Expr, GbnfError> {
        let mut items = Vec::new();
        loop {
            self.ws(nested);
            let Some(c) = self.peek() else { break };
            let item = match c {
                '"' => {
                    self.i += 1;
                    let mut lit = Vec::new();
                    loop {
                        match self.peek() {
                            None | Some('\n') => return Err(self.err("unterminated string literal")),
                            Some('"') => {
                                self.i += 1;
                                break;
                            }
                            Some('\\') => {
                                self.i += 1;
                                lit.push(self.escaped()?);
                            }
                            Some(c) => {
                                self.i += 1;
                                lit.push(c);
                            }
                        }
                    }
                    Expr::Lit(lit)
                }
                '[' => {
                    self.i += 1;
                    let negated = self.peek() == Some('^');
                    if negated {
                        self.i += 1;
                    }
                    let mut ranges = Vec::new();
                    loop {
                        let lo = match self.peek() {
                            None | Some('\n') => return Err(self.err("unterminated character class")),
                            Some(']') => {
                                self.i += 1;
                                break;
                            }
                            Some('\\') => {
                                self.i += 1;
                                self.escaped()?
                            }
                            Some(c) => {
                                self.i += 1;
                                c
                            }
                        };
                        let mut hi = lo;
                        if self.peek() == Some('-') && self.s.get(self.i + 1) != Some(&']') {
                            self.i += 1;
                            hi = match self.peek() {
                                Some('\\') => {
                                    self.i += 1;
                                    self.escaped()?
                                }
                                Some(c) => {
                                    self.i += 1;
                                    c
                                }
                                None => return Err(self.err("unterminated range")),
                            };
                        }
                        ranges.push((lo, hi));
                    }
                    Expr::Class { negated, ranges }
                }
                '(' => {
                    self.i += 1;
                    self.ws(true);
                    let e = self.alternatives(true)?;
                    self.ws(true);
                    if self.peek() != Some(')') {
                        return Err(self.err("expected ')'"));
                    }
                    self.i += 1;
                    e
                }
                c if c.is_ascii_alphanumeric() || c == '-' || c == '_' => {
                    let save = self.i;
                    let n = self.name().ok_or_else(|| self.err("expected a rule name"))?;
                    // A name followed by `::=` starts the next rule.
                    let mut j = self.i;
                    while matches!(self.s.get(j), Some(' ' | '\t')) {
                        j += 1;
                    }
                    if self.s[j.min(self.s.len())..].starts_with(&[':', ':', '=']) {
                        self.i = save;
                        break;
                    }
                    Expr::Ref(n)
                }
                _ => break,
            };
            let item = match self.peek() {
                Some('?') => {
                    self.i += 1;
                    Expr::Opt(Box::new(item))
                }
                Some('*') => {
                    self.i += 1;
                    Expr::Star(Box::new(item))
                }
                Some('+') => {
                    self.i += 1;
                    Expr::Plus(Box::new(item))
                }
                _ => item,
            };
            items.push(item);
        }
        Ok(Expr::Seq(items))
    }
}

impl Grammar {
    /// Reads a GBNF text.
    pub fn parse(text: &str) -> Result<Self, GbnfError> {
        let mut r = Reader { s: text.chars().collect(), i: 0 };
        let mut rules = BTreeMap::new();
        loop {
            r.ws(true);
            if r.peek().is_none() {
                break;
            }
            let name = r.name().ok_or_else(|| r.err("expected a rule name"))?;
            r.ws(false);
            for want in [':', ':', '='] {
                if r.peek() != Some(want) {
                    return Err(r.err("expected '::='"));
                }
                r.i += 1;
            }
            let e = r.alternatives(false)?;
            r.ws(false);
            match r.peek() {
                None | Some('\n') => {}
                Some(c) => return Err(r.err(format!("unexpected {c:?}"))),
            }
            rules.insert(name, e);
        }
        let g = Grammar { rules };
        for e in g.rules.values() {
            g.check_refs(e)?;
        }
        Ok(g)
    }

    fn check_refs(&self, e: &Expr) -> Result<(), GbnfError> {
        match e {
            Expr::Alt(v) | Expr::Seq(v) => v.iter().try_for_each(|x| self.check_refs(x)),
            Expr::Ref(n) if !self.rules.contains_key(n) => Err(GbnfError::Undefined(n.clone())),
            Expr::Opt(x) | Expr::Star(x) | Expr::Plus(x) => self.check_refs(x),
            _ => Ok(()),
        }
    }

    /// True when the whole of `text` is in the language of rule `start`.
    pub fn accepts(&self, start: &str, text: &str) -> Result<bool, GbnfError> {
        let e = self.rules.get(start).ok_or_else(|| GbnfError::NoStart(start.to_string()))?;
        let s: Vec<char> = text.chars().collect();
        let ends = self.ends(e, &s, vec![0], 0);
        Ok(ends.contains(&s.len()))
    }

    /// The set of end positions reachable by matching `e` from each of `starts`.
    fn ends(&self, e: &Expr, s: &[char], starts: Vec<usize>, depth: usize) -> Vec<usize> {
        if starts.is_empty() || depth > 256 {
            return Vec::new();
        }
        let mut out = match e {
            Expr::Lit(l) => starts
                .into_iter()
                .filter(|&p| s.len() >= p + l.len() && s[p..p + l.len()] == l[..])
                .map(|p| p + l.len())
                .collect(),
            Expr::Class { negated, ranges } => starts
                .into_iter()
                .filter(|&p| s.get(p).is_some_and(|c| ranges.iter().any(|(lo, hi)| (lo..=hi).contains(&c)) != *negated))
                .map(|p| p + 1)
                .collect(),
            Expr::Seq(items) => items.iter().fold(starts, |acc, it| self.ends(it, s, acc, depth + 1)),
            Expr::Alt(alts) => alts.iter().flat_map(|a| self.ends(a, s, starts.clone(), depth + 1)).collect(),
            Expr::Ref(n) => match self.rules.get(n) {
                Some(r) => self.ends(r, s, starts, depth + 1),
                None => Vec::new(),
            },
            Expr::Opt(x) => {
                let mut v = self.ends(x, s, starts.clone(), depth + 1);
                v.extend(starts);
                v
            }
            Expr::Star(x) | Expr::Plus(x) => {
                let mut all = if matches!(e, Expr::Star(_)) { starts.clone() } else { Vec::new() };
                let mut frontier = starts;
                while !frontier.is_empty() {
                    let mut next = self.ends(x, s, frontier, depth + 1);
                    next.sort_unstable();
                    next.dedup();
                    next.retain(|p| !all.contains(p));
                    all.extend(next.iter().copied());
                    frontier = next;
                }
                all
            }
        };
        out.sort_unstable();
        out.dedup();
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::action::{Decision, BIN_MAX};

    fn action_grammar() -> Grammar {
        Grammar::parse(action_gbnf()).expect("the action grammar parses")
    }

    #[test]
    fn interpreter_handles_the_subset() {
        let g = Grammar::parse("root ::= (\"a\" | [x-z])+ \"\\n\"? b*\nb ::= [^a]").unwrap();
        assert!(g.accepts("root", "axa\n").unwrap());
        assert!(g.accepts("root", "zbbq").unwrap());
        assert!(!g.accepts("root", "").unwrap());
        assert!(!g.accepts("root", "\n").unwrap());
        assert!(!g.accepts("root", "aa\na").unwrap());
        assert!(matches!(Grammar::parse("root ::= foo"), Err(GbnfError::Undefined(_))));
        assert!(matches!(Grammar::parse("root ::= \"a"), Err(GbnfError::Syntax { .. })));
        assert!(matches!(g.accepts("nope", "a"), Err(GbnfError::NoStart(_))));
    }

    /// Every one of the 99³ × 2 valid texts is accepted by both the grammar and
    /// the parser, and the parser reads back the bins that were written.
    #[test]
    fn grammar_accepts_every_valid_text() {
        let g = action_grammar();
        let mut n = 0u32;
        for f in 0..=BIN_MAX {
            for d in 0..=BIN_MAX {
                for y in 0..=BIN_MAX {
                    for land in [false, true] {
                        let t = format!("{f:02} {d:02} {y:02}{}", if land { " LAND" } else { "" });
                        assert!(g.accepts(ACTION_GBNF_ROOT, &t).unwrap(), "grammar rejects {t:?}");
                        let p = Decision::parse(&t).unwrap_or_else(|e| panic!("parser rejects {t:?}: {e}"));
                        assert_eq!((p.bins.forward, p.bins.down, p.bins.yaw, p.land), (f, d, y, land));
                        n += 1;
                    }
                }
            }
        }
        assert_eq!(n, 99 * 99 * 99 * 2);
    }

    /// Near-misses are rejected by both.
    #[test]
    fn grammar_and_parser_reject_the_invalid_corpus() {
        let g = action_grammar();
        let corpus = [
            "",
            " ",
            "00",
            "00 00",
            "00 00 0",
            "00 00 00 ",
            "00 00 00 L",
            "00 00 00 LAN",
            "00 00 00 LANDX",
            "00 00 00  LAND",
            "00 00 00LAND",
            "99 00 00",
            "00 99 00",
            "00 00 99",
            "9 00 00",
            "000 00 00",
            "00  00 00",
            "00 00 00\n",
            "\n00 00 00",
            "0a 00 00",
            "-1 00 00",
            "+1 00 00",
            "1.5 00 00",
            "NaN NaN NaN",
            "00 00 00 land",
            "00 00 00 STOP",
            "00 00 00 00",
            "00,00,00",
            "00\t00\t00",
            "ab cd ef",
            "LAND",
            " LAND",
            "00 00 00 LAND LAND",
            "０0 00 00",
            "00 00 00 LAND\n",
            "inf 00 00",
        ];
        for t in corpus {
            assert!(!g.accepts(ACTION_GBNF_ROOT, t).unwrap(), "grammar accepts {t:?}");
            assert!(Decision::parse(t).is_err(), "parser accepts {t:?}");
        }
    }

    /// Every string of up to 5 characters over a small hostile alphabet is
    /// judged alike by the grammar and the parser (exhaustive, ~100k strings);
    /// longer strings are covered by the property test in `tests/codec_props.rs`.
    #[test]
    fn grammar_equals_parser_on_short_strings() {
        let g = action_grammar();
        let alpha: Vec<char> = "09 8LAND\n".chars().collect();
        let mut buf = String::new();
        fn rec(g: &Grammar, alpha: &[char], buf: &mut String, left: usize) {
            let a = g.accepts(ACTION_GBNF_ROOT, buf).unwrap();
            assert_eq!(a, Decision::parse(buf).is_ok(), "disagree on {buf:?}");
            if left == 0 {
                return;
            }
            for &c in alpha {
                buf.push(c);
                rec(g, alpha, buf, left - 1);
                buf.pop();
            }
        }
        rec(&g, &alpha, &mut buf, 5);
    }
}
