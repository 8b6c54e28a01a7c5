//! [`DtConfig`]: the architecture of the multi-agent Decision Transformer, with named presets.

use serde::{Deserialize, Serialize};

use crate::{ModelError, Result};

/// How agents share a sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum AgentMode {
    /// SO2-MADT: one sequence per step `[RTG, STG, o^p1, a^p1, ..., o^pN, a^pN]`; agents see
    /// the actions already chosen at this step by higher-priority agents.
    #[default]
    Joint,
    /// MADT: every agent its own sequence `[RTG, STG, o, a]`, no cross-agent attention.
    Independent,
}

/// The action space the heads produce.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum ActionKind {
    /// `n` discrete actions: categorical head with availability masks.
    Discrete {
        /// Number of actions.
        n: usize,
    },
    /// A `dim`-dimensional box: Gaussian head with bounded log-std.
    Continuous {
        /// Action dimensions per agent.
        dim: usize,
    },
}

/// The sizes of the task a model is built for (from the environment's spec).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DtTask {
    /// Agents `N`.
    pub n_agents: usize,
    /// Per-agent observation size (padded to the largest agent's).
    pub obs_dim: usize,
    /// Actions.
    pub action: ActionKind,
    /// Safety kinds `S`.
    pub n_safety: usize,
}

impl DtTask {
    /// Checks that every size is positive.
    pub fn validate(&self) -> Result<()> {
        let action = match self.action {
            ActionKind::Discrete { n } => n,
            ActionKind::Continuous { dim } => dim,
        };
        if self.n_agents == 0 || self.obs_dim == 0 || action == 0 || self.n_safety == 0 {
            return Err(ModelError::InvalidConfig(format!(
                "every task size must be > 0: {self:?}"
            )));
        }
        Ok(())
    }
}

/// Architecture and conditioning switches. Task sizes (agents, observation and action
/// spaces, safety kinds) come from the environment's spec when the model is built.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DtConfig {
    /// Width of every token embedding.
    pub d_model: usize,
    /// Transformer blocks.
    pub n_layers: usize,
    /// Attention heads; must divide `d_model`.
    pub n_heads: usize,
    /// Hidden width of the MLP as a multiple of `d_model`.
    pub mlp_ratio: usize,
    /// Context `K`: timesteps in one window.
    pub context_len: usize,
    /// Rows of the learned timestep embedding (episode limit + `K` covers padding).
    pub max_timestep: usize,
    /// Joint (SO2-MADT) or independent (MADT) sequences.
    pub agent_mode: AgentMode,
    /// Condition on Safety-To-Go (off: RTG only, the MADT/DT baseline).
    pub use_stg: bool,
    /// Bounds of a Gaussian head's log standard deviation.
    pub log_std_min: f32,
    /// Upper bound of a Gaussian head's log standard deviation.
    pub log_std_max: f32,
}

impl Default for DtConfig {
    /// [`so2_base`](Self::so2_base).
    fn default() -> Self {
        Self::so2_base()
    }
}

impl DtConfig {
    /// SO2-MADT's base model: d 64, 3 layers, 4 heads, MLP 4x, K 10.
    pub fn so2_base() -> Self {
        Self {
            d_model: 64,
            n_layers: 3,
            n_heads: 4,
            mlp_ratio: 4,
            context_len: 10,
            max_timestep: 1024,
            agent_mode: AgentMode::Joint,
            use_stg: true,
            log_std_min: -5.0,
            log_std_max: 2.0,
        }
    }

    /// The released MADT's size: d 32, 2 layers, 2 heads, MLP 2x, independent agents.
    pub fn madt_small() -> Self {
        Self {
            d_model: 32,
            n_layers: 2,
            n_heads: 2,
            mlp_ratio: 2,
            agent_mode: AgentMode::Independent,
            ..Self::so2_base()
        }
    }

    /// A preset by name: `so2_base` or `madt_small`.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "so2_base" => Ok(Self::so2_base()),
            "madt_small" => Ok(Self::madt_small()),
            other => Err(ModelError::InvalidConfig(format!(
                "unknown preset `{other}` (known: so2_base, madt_small)"
            ))),
        }
    }

    /// Checks ranges and consistency.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(ModelError::InvalidConfig(m));
        for (name, v) in [
            ("d_model", self.d_model),
            ("n_layers", self.n_layers),
            ("n_heads", self.n_heads),
            ("mlp_ratio", self.mlp_ratio),
            ("context_len", self.context_len),
        ] {
            if v == 0 {
                return bad(format!("{name} must be > 0"));
            }
        }
        if !self.d_model.is_multiple_of(self.n_heads) {
            return bad(format!(
                "n_heads ({}) must divide d_model ({})",
                self.n_heads, self.d_model
            ));
        }
        if self.max_timestep < self.context_len {
            return bad("max_timestep must be >= context_len".into());
        }
        if !(self.log_std_min.is_finite()
            && self.log_std_max.is_finite()
            && self.log_std_min < self.log_std_max)
        {
            return bad("log_std_min must be finite and below log_std_max".into());
        }
        Ok(())
    }

    /// Conditioning tokens per step: RTG, plus STG when `use_stg`.
    pub fn conditioning_tokens(&self) -> usize {
        1 + usize::from(self.use_stg)
    }

    /// Tokens per timestep of one sequence: `cond + 2N` joint, `cond + 2` independent.
    pub fn tokens_per_step(&self, n_agents: usize) -> usize {
        match self.agent_mode {
            AgentMode::Joint => self.conditioning_tokens() + 2 * n_agents,
            AgentMode::Independent => self.conditioning_tokens() + 2,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_valid_and_sized_as_documented() {
        let b = DtConfig::so2_base();
        b.validate().unwrap();
        assert_eq!(
            (b.d_model, b.n_layers, b.n_heads, b.context_len),
            (64, 3, 4, 10)
        );
        let m = DtConfig::madt_small();
        m.validate().unwrap();
        assert_eq!(
            (m.d_model, m.n_layers, m.n_heads, m.mlp_ratio),
            (32, 2, 2, 2)
        );
        assert_eq!(DtConfig::preset("madt_small").unwrap(), m);
        assert!(DtConfig::preset("gpt4").is_err());
    }

    #[test]
    fn token_layout() {
        let mut c = DtConfig::so2_base();
        assert_eq!(c.tokens_per_step(5), 2 + 10);
        c.use_stg = false;
        assert_eq!(c.tokens_per_step(5), 1 + 10);
        c.agent_mode = AgentMode::Independent;
        assert_eq!(c.tokens_per_step(5), 3);
    }

    #[test]
    fn rejects_bad_configs() {
        let mut c = DtConfig::so2_base();
        c.n_heads = 3;
        assert!(c.validate().is_err());
        let mut c = DtConfig::so2_base();
        c.log_std_min = 3.0;
        assert!(c.validate().is_err());
        assert!(serde_json::from_str::<DtConfig>(r#"{"d_modle": 3}"#).is_err());
    }

    #[test]
    fn serde_defaults_fill_missing_fields() {
        let c: DtConfig =
            serde_json::from_str(r#"{"d_model": 128, "agent_mode": "independent"}"#).unwrap();
        assert_eq!(
            (c.d_model, c.n_layers, c.agent_mode),
            (128, 3, AgentMode::Independent)
        );
    }
}
