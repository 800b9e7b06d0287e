//! candle speed of the tiny VLA: one inference forward (logits at the action
//! positions of one observation) and one training step (forward + backward +
//! AdamW) on a batch of 8, with the fused training ops and with candle's plain
//! op compositions, for `configs/fixture.toml` and `configs/tiny.toml`.

use aerodpo_trainer::llama::Tokenizer;
use aerodpo_trainer::train::{action_loss, ActionBatch};
use aerodpo_trainer::{init, obs, ModelConfig};
use candle_core::Device;
use candle_nn::{AdamW, Optimizer, ParamsAdamW};
use criterion::{criterion_group, criterion_main, Criterion};
use std::path::Path;

fn bench(c: &mut Criterion) {
    let dev = Device::Cpu;
    for name in ["fixture", "tiny"] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs").join(format!("{name}.toml"));
        let cfg = ModelConfig::from_file(&path).unwrap();
        let vm = init::init(&cfg, 0, &dev).unwrap();
        let tok = Tokenizer::for_config(&cfg).unwrap();
        let o = obs::observations(1, 8, cfg.mosaic.view_size);
        let actions: Vec<String> = (0..8).map(|i| format!("{:02} 49 {:02}", i * 10, 98 - i * 10)).collect();
        let one = ActionBatch::new(&vm.model, &tok, &o[..1], &actions[..1], &dev).unwrap();
        let batch = ActionBatch::new(&vm.model, &tok, &o, &actions, &dev).unwrap();
        let mut g = c.benchmark_group(name);
        g.sample_size(10);
        g.bench_function("forward_1", |b| {
            b.iter(|| aerodpo_trainer::train::action_logits(&vm.model, &one).unwrap());
        });
        let mut opt = AdamW::new(vm.varmap.all_vars(), ParamsAdamW { lr: 1e-4, ..Default::default() }).unwrap();
        // The fused one-node ops (default) and candle's plain compositions they
        // replace (same values and gradients), measured side by side.
        for (label, fused) in [("train_step_8", true), ("train_step_8_plain_ops", false)] {
            aerodpo_trainer::model::ops::set_fused(fused);
            g.bench_function(label, |b| {
                b.iter(|| {
                    let loss = action_loss(&vm.model, &batch).unwrap();
                    opt.backward_step(&loss).unwrap();
                });
            });
        }
        aerodpo_trainer::model::ops::set_fused(true);
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
