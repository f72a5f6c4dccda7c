//! The simulated drone (see [`deep_ibvs::ros::plant_node`]).
fn main() {
    std::process::exit(deep_ibvs::ros::plant_node::main());
}
