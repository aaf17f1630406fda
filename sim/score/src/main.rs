fn main() -> std::process::ExitCode { sgloc_runtime::run_stage::<sgloc_score::ScoreStage>() }
