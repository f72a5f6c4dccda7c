//! `deep_ibvs replay BAG`: feeds a bag's camera images through the servo
//! in-process, as ibvs_node would, and prints one JSON line per image (the
//! golden files of rosbag_tests/ are this output).

use std::io::Write;
use std::path::PathBuf;

use clap::Args;

use crate::ros::bag::replay;
use crate::servo::ServoParams;

/// Options of `deep_ibvs replay`.
#[derive(Debug, Clone, Args)]
pub struct ReplayArgs {
    pub bag: PathBuf,
    /// ibvs_node's parameters (YAML; default: the paper's setup).
    #[arg(long)]
    pub config: Option<PathBuf>,
    #[arg(long, default_value = "/bebop/image_raw")]
    pub image_topic: String,
    #[arg(long, default_value = "/bebop/camera_info")]
    pub info_topic: String,
}

pub fn main(args: &ReplayArgs, out: &mut dyn Write) -> Result<(), String> {
    let params = match &args.config {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            ServoParams::from_yaml(&text).map_err(|e| e.to_string())?
        }
        None => ServoParams::default(),
    };
    for step in replay(&args.bag, &params, &args.image_topic, &args.info_topic)? {
        let line = serde_json::to_string(&step).map_err(|e| e.to_string())?;
        writeln!(out, "{line}").map_err(|e| e.to_string())?;
    }
    Ok(())
}
