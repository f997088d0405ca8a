//! Adjust a BAL file from the command line, for profiling the core without Python:
//! `cargo run --release --example adjust_bal -- FILE [method] [threads] [name=value ...]`.

use std::ops::ControlFlow;
use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let path = PathBuf::from(
        args.next()
            .ok_or("usage: adjust_bal FILE [method] [threads]")?,
    );
    let method = args.next().unwrap_or_else(|| "least_squares".into());
    let threads: usize = args.next().map(|t| t.parse()).transpose()?.unwrap_or(0);
    let bal = krarup_core::read_bal(&path)?;
    let mut options = krarup_core::io::bal_options();
    options.set("method", &method)?;
    for pair in args {
        let (name, value) = pair.split_once('=').ok_or("settings are name=value")?;
        options.set(name, value)?;
    }
    options.validate()?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    let start = std::time::Instant::now();
    let outcome = pool.install(|| {
        krarup_core::adjust_bal(bal, &options, 1.0, &mut |_| ControlFlow::Continue(()))
    })?;
    let a = &outcome.adjustment;
    println!(
        "{}: {} iterations, cost {:.6}, {:.3} s, {:?}",
        a.status.name(),
        a.trace.len(),
        outcome.image_cost(false),
        start.elapsed().as_secs_f64(),
        outcome.timings
    );
    Ok(())
}
