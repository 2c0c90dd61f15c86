//! The human-readable model card (`MODEL_CARD.md`) an encoder folder
//! ships with: how it was made and its validation scores at every step.

use super::pretrain::{EvalRecord, Score, Target};
use super::EncoderCard;

pub(super) fn model_card(
    card: &EncoderCard,
    records: &[EvalRecord],
    start_val: Option<&[Score]>,
    command: &str,
    params: usize,
) -> String {
    let mut s = String::new();
    let convs: Vec<String> = card
        .conv_channels
        .iter()
        .zip(&card.conv_geometry)
        .map(|(c, [k, s])| format!("{k}x{k}/{s} → {c}"))
        .collect();
    s += "# Frame encoder\n\n";
    s += &format!(
        "A {}x{} RGB CNN (conv {}, ReLU; a linear layer to {} features, ReLU; {params} parameters), pretrained offline by `aap pretrain-encoder` on rendered shards, to be loaded frozen by `aap train` and `aap pretrain` (`[encoder] path`).\n\n",
        card.width,
        card.height,
        convs.join(", "),
        card.features
    );
    s += &format!("- command: `{command}`\n");
    s += &format!(
        "- training data: `{}`; validation data: `{}`\n",
        card.data.display(),
        card.val.display()
    );
    let names: Vec<String> = card.targets.iter().map(|t| t.name().to_string()).collect();
    s += &format!(
        "- targets: {} (see `train/src/encoder/pretrain/`)\n",
        names.join(", ")
    );
    if let Some(m) = card.semantic_near {
        s += &format!(
            "- the detector's last cell per category: a pixel of it within {m} m depth (an `End` there can win)\n"
        );
    }
    s += &format!("- steps: {}, seed {}\n", card.steps, card.seed);
    if let Some(src) = &card.refit_of {
        s += &format!(
            "- a refit: the CNN is that of an encoder trained {} steps on `{}` (targets {}), loaded frozen and unchanged; only the detector was trained here, starting from that encoder's (step 0 below)\n",
            src.steps,
            src.data.display(),
            src.targets
                .iter()
                .map(|t| t.name())
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    if let Some(r) = records.last() {
        s += &format!(
            "- wall time: {:.0} s of training, resumes included\n",
            r.wall_seconds
        );
    }
    s += "\n## Validation (held-out houses)\n\nThe error is the MSE (BCE in nats for semantic); AUC: semantic's mean ROC AUC of \"the category is in the frame\" (large: over 16 pixels of it, against none; near: the near cell, for a pixel of it within the near depth); AUC, blocked: free space's ROC AUC of \"under 0.75 m free ahead\".\n\n| step | target | error | predict the training mean | explained | AUC | AUC, large | AUC, near | AUC, blocked |\n|---|---|---|---|---|---|---|---|---|\n";
    let start = start_val.map(|v| (0, v));
    for (step, val) in start
        .into_iter()
        .chain(records.iter().map(|r| (r.step, &r.val[..])))
    {
        for v in val {
            let [auc, large, near, blocked] = v.auc_cells();
            s += &format!(
                "| {} | {} | {:.4} | {:.4} | {:.1}% | {auc} | {large} | {near} | {blocked} |\n",
                step,
                v.target.name(),
                v.loss,
                v.baseline_loss,
                100.0 * v.explained,
            );
        }
    }
    s += "\n## Limits\n\nTrained on procedural houses at one camera setting; it knows nothing of real images. The features say what the targets needed (layout depth, motion between frames";
    s += if card.targets.contains(&Target::Semantic) {
        ", which categories show in which cell of the frame), no more.\n"
    } else {
        "), not object categories.\n"
    };
    s
}
