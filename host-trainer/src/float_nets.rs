//! Stand-in for `bex_core::export`'s float network types (CONTRACTS.md), used until core-nostd's
//! export module is merged; identical field layout, so the switch is an import change.
/// One fully connected layer; `weights` row-major `[out][in]`, like torch's `Linear.weight`.
#[derive(Clone, Debug, PartialEq)]
pub struct FloatLayer {
    pub in_dim: usize,
    pub out_dim: usize,
    pub weights: Vec<f32>,
    pub bias: Vec<f32>,
}

/// ReLU between layers, none after the last.
#[derive(Clone, Debug, PartialEq)]
pub struct FloatMlp {
    pub layers: Vec<FloatLayer>,
}

/// The actor: ReLU after every trunk layer, then the mean and log-std heads.
#[derive(Clone, Debug, PartialEq)]
pub struct FloatActor {
    pub trunk: FloatMlp,
    pub mean: FloatLayer,
    pub log_std: FloatLayer,
}
