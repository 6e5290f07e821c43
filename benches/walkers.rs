//! The synthetic scene of the benches and of the harness's timing program
//! (`examples/bench_predict.rs` includes this file): walkers on a plaza at about 0.06 agents
//! per m² (Zara-like density), 0.8-1.6 m/s, gently turning; the plaza grows with the number
//! of agents. Deterministic for a seed, with its own generator (no `rand`).
use visionnet_core::config::Config;
use visionnet_core::data::AgentHistory;

/// A small deterministic generator.
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

/// `n` walkers' observed histories (`config.t_obs` steps, `config.dt` apart).
pub fn walkers(config: &Config, n: usize, seed: u64) -> Vec<AgentHistory> {
    let mut rng = Lcg(seed.wrapping_mul(0x9E3779B97F4A7C15) ^ 0xD1B54A32D192ED03);
    let side = (n as f64 / 0.06).sqrt().max(8.0);
    (0..n)
        .map(|id| {
            let mut p = [rng.next() * side, rng.next() * side];
            let mut heading = rng.next() * std::f64::consts::TAU;
            let speed = 0.8 + 0.8 * rng.next();
            let turn = (rng.next() - 0.5) * 0.2;
            let positions = (0..config.t_obs)
                .map(|_| {
                    let here = p;
                    p[0] += speed * config.dt * heading.cos();
                    p[1] += speed * config.dt * heading.sin();
                    heading += turn;
                    here
                })
                .collect();
            AgentHistory {
                id: (id as i64).into(),
                positions,
                width: config.width,
            }
        })
        .collect()
}
