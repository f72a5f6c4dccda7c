//! `deep_ibvs print --out PATH`: writes the procedural target print (the
//! texture the simulator hangs on its wall) as a PNG. The shipped
//! `models/target_print.png`, against which the servo verifies every
//! detection, is this command's output; print it to fly at a real one, or
//! replace the file (`~template`) with a photo of your own target.

use std::io::Write;
use std::path::PathBuf;

use clap::Args;

/// Options of `deep_ibvs print`.
#[derive(Debug, Clone, Args)]
pub struct PrintArgs {
    #[arg(long, default_value = crate::perception::verify::DEFAULT_TEMPLATE)]
    pub out: PathBuf,
}

pub fn main(args: &PrintArgs, out: &mut dyn Write) -> Result<(), String> {
    let print = crate::plant::texture::target_texture();
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    print
        .save_png(&args.out)
        .map_err(|e| format!("{}: {e}", args.out.display()))?;
    writeln!(out, "wrote {} ({}x{})", args.out.display(), print.width, print.height).map_err(|e| e.to_string())
}
