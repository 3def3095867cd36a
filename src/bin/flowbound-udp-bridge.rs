//! The udp bridge: plays the plant's role in the flowbound stack with the
//! boom's real I/O. Thin glue over [`flowbound::stack::stages::run_bridge`].

#[global_allocator]
static ALLOC: flowbound::stack::alloc::CountingAlloc = flowbound::stack::alloc::CountingAlloc;

fn main() -> std::process::ExitCode {
    flowbound::stack::stages::main_bridge(flowbound_model::config::PlantKind::Udp)
}
