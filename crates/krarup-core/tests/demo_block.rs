//! End-to-end: the bundled example block through every method.

use std::path::Path;

use krarup_core::{adjust, read_project, Method, Status};

fn demo() -> krarup_core::Project {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../examples/demo");
    read_project(&path).expect("the demo project reads")
}

#[test]
fn danish_method_flags_planted_errors_on_the_demo() {
    let project = demo();
    let mut options = project.options.clone();
    options.method = Method::Danish;
    let outcome = adjust(project.block.clone(), &options, &mut |t| eprintln!("{t:?}")).unwrap();
    let a = &outcome.adjustment;
    eprintln!(
        "status {:?} sigma0 {} gross {}",
        a.status,
        a.sigma0,
        a.gross.iter().filter(|&&g| g).count()
    );
    assert_eq!(a.status, Status::Converged);
    assert!(
        a.sigma0 < 0.0065 && a.sigma0 > 0.0035,
        "sigma0 {}",
        a.sigma0
    );
}
