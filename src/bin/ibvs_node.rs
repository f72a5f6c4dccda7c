//! The servo node (see [`deep_ibvs::ros::ibvs_node`]).
fn main() {
    std::process::exit(deep_ibvs::ros::ibvs_node::main());
}
