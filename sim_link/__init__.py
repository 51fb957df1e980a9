"""sim_link: a quadrotor + load plant with a PX4-like flight controller behind MAVLink."""
