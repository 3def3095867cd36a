//! The clock process with the simulated boom.

#[global_allocator]
static ALLOC: flowbound_runtime::alloc::CountingAlloc = flowbound_runtime::alloc::CountingAlloc;

fn main() -> std::process::ExitCode {
    flowbound_runtime::runner::plant_main(flowbound_model::config::PlantKind::Sim)
}
