//! `althold identify`: the drone's model from its own flight (paper sec. 3.1, Fig. 2).

use crate::cli::*;
use althold_analysis::identify::{self, Options};
use anyhow::{Context, Result, bail};

pub fn run(a: IdentifyArgs) -> Result<i32> {
    let d = match a.d.trim() {
        "auto" => None,
        n => Some(n.parse::<usize>().map_err(|_| {
            anyhow::anyhow!("--d {n:?}: expected auto or a number of samples (1..20)")
        })?),
    };
    for path in [&a.out, &a.plot].into_iter().flatten() {
        if path.exists() {
            bail!("{} exists: not overwritten", path.display());
        }
    }
    let opts = Options {
        d,
        from_k: a.from_k,
        drone_id: a.drone_id,
        offset: a.offset,
        // clap allows only these two.
        method: if a.method == "iv" {
            identify::Method::Iv
        } else {
            identify::Method::Pem
        },
    };
    let rec = althold_recorder::mcap_io::read(&a.run)?;
    let cfg = rec.config()?;
    let flight = identify::flight(&rec, &opts).with_context(|| a.run.display().to_string())?;
    let validation = match &a.validate {
        Some(v) => {
            let rv = althold_recorder::mcap_io::read(v)?;
            let cv = rv.config()?;
            if cv.model.ts_s != cfg.model.ts_s {
                bail!(
                    "--validate {}: sampled at Ts = {} s, the flight at {} s",
                    v.display(),
                    cv.model.ts_s,
                    cfg.model.ts_s
                );
            }
            let fv = identify::flight(
                &rv,
                &Options {
                    from_k: 0,
                    ..opts.clone()
                },
            )
            .with_context(|| format!("--validate {}", v.display()))?;
            Some((v.display().to_string(), fv))
        }
        None => None,
    };
    let id = identify::identify(
        &flight,
        &opts,
        cfg.model.ts_s,
        &cfg.model,
        validation.as_ref().map(|(n, f)| (n.as_str(), f)),
    )
    .with_context(|| a.run.display().to_string())?;
    if a.json {
        println!("{}", serde_json::to_string(&id)?);
    } else {
        print!("{}", id.render());
    }
    if let Some(out) = &a.out {
        let text = id.model_toml(&a.run.display().to_string())?;
        althold_config::config::GraphConfig::from_toml(&text)
            .context("the identified model does not make a valid config")?;
        std::fs::write(out, text).with_context(|| format!("cannot write {}", out.display()))?;
        eprintln!("wrote {} (use it with --config)", out.display());
    }
    if let Some(plot) = &a.plot {
        let on = validation.as_ref().map_or(&flight, |(_, f)| f);
        let title = match &id.validated_on {
            Some(v) => format!("Vertical thrust to altitude model validation on {v}"),
            None => "Vertical thrust to altitude model validation".to_string(),
        };
        identify::draw_fig2(&id, on, plot, &title)?;
        eprintln!("wrote {}", plot.display());
    }
    Ok(0)
}
