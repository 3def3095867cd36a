//! The pressure-guard stage process: one line over the runtime's generic runner.

#[global_allocator]
static ALLOC: flowbound_runtime::alloc::CountingAlloc = flowbound_runtime::alloc::CountingAlloc;

fn main() -> std::process::ExitCode {
    flowbound_runtime::runner::stage_main::<flowbound_pressure_guard::PressureGuard>()
}
