//! Recipes: a training run as a file (`recipes/*.toml`), its stages the
//! trainer's own subcommands with their flags as keys.
//!
//! ```toml
//! name = "sft-gc"
//! threads = 1            # training threads of every stage (RAYON_NUM_THREADS)
//! [[stage]]
//! name = "gb"
//! command = "sft"        # an aerodpo-train subcommand
//! data = ["data/x"]      # --data data/x   (multi-valued flags are arrays)
//! land_repeat = 12       # --land-repeat 12
//! jitter_keep_colour_words = true   # a boolean flag
//! ```
//!
//! A stage becomes the command line `aerodpo-train <command> --<key> <value>…`
//! and is parsed by the same `clap` definition as a typed command, so a key
//! that is not a flag of its command, or a value of the wrong kind, is an
//! error naming the stage and the key; flags given on the command line after
//! the recipe override its keys.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};

/// One stage: a subcommand and its arguments.
#[derive(Debug, Clone, PartialEq)]
pub struct Stage {
    /// The stage's name (unique in the recipe).
    pub name: String,
    /// The subcommand.
    pub command: String,
    /// Its arguments as the command line would carry them.
    pub args: Vec<String>,
}

/// A recipe file.
#[derive(Debug, Clone, PartialEq)]
pub struct Recipe {
    /// Where it was read from.
    pub path: PathBuf,
    /// Its name.
    pub name: String,
    /// Training threads (`threads`), if set.
    pub threads: Option<usize>,
    /// The stages, in order.
    pub stages: Vec<Stage>,
}

fn scalar(v: &toml::Value) -> Option<String> {
    match v {
        toml::Value::String(s) => Some(s.clone()),
        toml::Value::Integer(i) => Some(i.to_string()),
        toml::Value::Float(f) => Some(f.to_string()),
        _ => None,
    }
}

impl Recipe {
    /// Reads a recipe; `cmd` is the trainer's command definition, used to
    /// spell each key as its flag (and how its values are separated).
    pub fn load(path: &Path, cmd: &clap::Command) -> Result<Self> {
        let text = std::fs::read_to_string(path).with_context(|| format!("reading the recipe {}", path.display()))?;
        let table: toml::Table =
            text.parse().with_context(|| format!("the recipe {} is not valid TOML", path.display()))?;
        let at = |what: String| anyhow::anyhow!("recipe {}: {what}", path.display());
        let mut recipe = Recipe { path: path.to_path_buf(), name: String::new(), threads: None, stages: Vec::new() };
        for (k, v) in &table {
            match (k.as_str(), v) {
                ("name", toml::Value::String(s)) => recipe.name = s.clone(),
                ("description", toml::Value::String(_)) => {}
                ("threads", toml::Value::Integer(n)) if *n >= 1 => recipe.threads = Some(*n as usize),
                ("stage", toml::Value::Array(stages)) => {
                    for (i, s) in stages.iter().enumerate() {
                        let s = s.as_table().ok_or_else(|| at(format!("stage {} is not a table", i + 1)))?;
                        recipe.stages.push(Self::stage(s, i, cmd).map_err(|e| at(e.to_string()))?);
                    }
                }
                (k, _) => {
                    return Err(at(format!(
                        "unknown or mistyped key `{k}` (name, description, threads ≥ 1, [[stage]])"
                    )))
                }
            }
        }
        if recipe.stages.is_empty() {
            return Err(at("no [[stage]]".into()));
        }
        for (i, s) in recipe.stages.iter().enumerate() {
            if recipe.stages[..i].iter().any(|t| t.name == s.name) {
                return Err(at(format!("two stages are named {:?}", s.name)));
            }
        }
        Ok(recipe)
    }

    fn stage(t: &toml::Table, i: usize, cmd: &clap::Command) -> Result<Stage> {
        let name = match t.get("name") {
            Some(toml::Value::String(s)) => s.clone(),
            _ => format!("stage {}", i + 1),
        };
        let Some(toml::Value::String(command)) = t.get("command") else {
            bail!("{name}: `command` (an aerodpo-train subcommand) is missing");
        };
        let sub = cmd
            .find_subcommand(command)
            .ok_or_else(|| anyhow::anyhow!("{name}: `{command}` is not an aerodpo-train subcommand"))?;
        let mut args = Vec::new();
        for (k, v) in t {
            if k == "name" || k == "command" {
                continue;
            }
            let flag = k.replace('_', "-");
            let arg = sub
                .get_arguments()
                .find(|a| a.get_long() == Some(flag.as_str()))
                .ok_or_else(|| anyhow::anyhow!("{name}: `{k}` is not a flag of `aerodpo-train {command}`"))?;
            match v {
                toml::Value::Boolean(true) => args.push(format!("--{flag}")),
                toml::Value::Boolean(false) => {}
                toml::Value::Array(items) => {
                    let vals: Vec<String> = items
                        .iter()
                        .map(|x| {
                            scalar(x).ok_or_else(|| anyhow::anyhow!("{name}: `{k}` holds a value that is not a scalar"))
                        })
                        .collect::<Result<_>>()?;
                    if vals.is_empty() {
                        continue;
                    }
                    args.push(format!("--{flag}"));
                    match arg.get_value_delimiter() {
                        Some(d) => args.push(vals.join(&d.to_string())),
                        None => args.extend(vals),
                    }
                }
                v => {
                    args.push(format!("--{flag}"));
                    args.push(scalar(v).ok_or_else(|| anyhow::anyhow!("{name}: `{k}` has a value of no usable kind"))?);
                }
            }
        }
        Ok(Stage { name, command: command.clone(), args })
    }

    /// The stages to run: all, or from `from` on, or `only` one.
    pub fn select(&self, only: Option<&str>, from: Option<&str>) -> Result<&[Stage]> {
        let find = |n: &str| {
            self.stages.iter().position(|s| s.name == n).ok_or_else(|| {
                let names: Vec<&str> = self.stages.iter().map(|s| s.name.as_str()).collect();
                anyhow::anyhow!("recipe {} has no stage {n:?} (stages: {})", self.path.display(), names.join(", "))
            })
        };
        Ok(match (only, from) {
            (Some(n), _) => {
                let i = find(n)?;
                &self.stages[i..=i]
            }
            (None, Some(n)) => &self.stages[find(n)?..],
            (None, None) => &self.stages,
        })
    }
}

/// The recipe options taken off an `aerodpo-train <command> --recipe FILE …`
/// command line: the recipe, `--stage NAME`, `--from NAME`, `--dry-run`, and
/// the remaining arguments (overrides for the stages of that command).
#[derive(Debug, Clone, PartialEq)]
pub struct RecipeArgs {
    /// The subcommand the recipe was given to.
    pub command: String,
    /// The recipe file.
    pub recipe: PathBuf,
    /// Only this stage.
    pub stage: Option<String>,
    /// This stage and the ones after it.
    pub from: Option<String>,
    /// Print the stages' command lines instead of running them.
    pub dry_run: bool,
    /// Flags that override the recipe's keys.
    pub overrides: Vec<String>,
}

impl RecipeArgs {
    /// `None` when `args` (without the program name) carry no `--recipe`.
    pub fn take(args: &[String]) -> Result<Option<Self>> {
        let Some(command) = args.first() else { return Ok(None) };
        if !args.iter().any(|a| a == "--recipe" || a.starts_with("--recipe=")) {
            return Ok(None);
        }
        let mut r = RecipeArgs {
            command: command.clone(),
            recipe: PathBuf::new(),
            stage: None,
            from: None,
            dry_run: false,
            overrides: Vec::new(),
        };
        let mut it = args[1..].iter();
        while let Some(a) = it.next() {
            let (key, inline) = match a.split_once('=') {
                Some((k, v)) if k.starts_with("--") => (k, Some(v.to_string())),
                _ => (a.as_str(), None),
            };
            let mut value = |what: &str| -> Result<String> {
                inline.clone().or_else(|| it.next().cloned()).ok_or_else(|| anyhow::anyhow!("{what} needs a value"))
            };
            match key {
                "--recipe" => r.recipe = PathBuf::from(value("--recipe")?),
                "--stage" => r.stage = Some(value("--stage")?),
                "--from" => r.from = Some(value("--from")?),
                "--dry-run" => r.dry_run = true,
                _ => r.overrides.push(a.clone()),
            }
        }
        Ok(Some(r))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::{Arg, ArgAction, Command};

    fn cmd() -> Command {
        Command::new("t").subcommand(
            Command::new("sft")
                .arg(Arg::new("data").long("data").num_args(1..))
                .arg(Arg::new("steps").long("steps"))
                .arg(Arg::new("hints").long("stop-hints").value_delimiter(','))
                .arg(Arg::new("keep").long("keep-words").action(ArgAction::SetTrue)),
        )
    }

    fn write(text: &str) -> (tempfile::TempDir, PathBuf) {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("r.toml");
        std::fs::write(&p, text).unwrap();
        (d, p)
    }

    #[test]
    fn keys_become_the_flags_of_their_command() {
        let (_d, p) = write(
            "name = \"x\"\nthreads = 1\n[[stage]]\nname = \"a\"\ncommand = \"sft\"\ndata = [\"d1\", \"d2\"]\nsteps = 10\nstop_hints = [\"here\", \"forward-left\"]\nkeep_words = true\n",
        );
        let r = Recipe::load(&p, &cmd()).unwrap();
        assert_eq!(r.threads, Some(1));
        assert_eq!(
            r.stages[0].args,
            ["--data", "d1", "d2", "--keep-words", "--steps", "10", "--stop-hints", "here,forward-left"]
        );
        assert_eq!(r.select(Some("a"), None).unwrap().len(), 1);
        assert!(r.select(Some("zz"), None).unwrap_err().to_string().contains("no stage \"zz\""));
    }

    #[test]
    fn a_wrong_key_or_command_names_the_stage_and_the_key() {
        for (text, says) in [
            (
                "[[stage]]\nname = \"a\"\ncommand = \"sft\"\nstepz = 1\n",
                "a: `stepz` is not a flag of `aerodpo-train sft`",
            ),
            ("[[stage]]\nname = \"b\"\ncommand = \"fly\"\n", "b: `fly` is not an aerodpo-train subcommand"),
            ("[[stage]]\nname = \"c\"\n", "c: `command`"),
            ("epochs = 3\n[[stage]]\ncommand = \"sft\"\n", "unknown or mistyped key `epochs`"),
            ("name = \"n\"\n", "no [[stage]]"),
            (
                "[[stage]]\nname = \"a\"\ncommand = \"sft\"\n[[stage]]\nname = \"a\"\ncommand = \"sft\"\n",
                "two stages are named \"a\"",
            ),
        ] {
            let (_d, p) = write(text);
            let e = Recipe::load(&p, &cmd()).unwrap_err().to_string();
            assert!(e.contains(says) && e.contains("r.toml"), "{e}");
        }
    }

    #[test]
    fn recipe_options_are_taken_off_the_command_line() {
        let args: Vec<String> = ["sft", "--recipe", "r.toml", "--steps", "5", "--stage=gb", "--dry-run"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let r = RecipeArgs::take(&args).unwrap().unwrap();
        assert_eq!((r.recipe.to_str(), r.stage.as_deref(), r.dry_run), (Some("r.toml"), Some("gb"), true));
        assert_eq!(r.overrides, ["--steps", "5"]);
        assert!(RecipeArgs::take(&args[..1]).unwrap().is_none());
    }
}
