"""trailflow's operators and the domain code they share (camera, SLAM, people, maps)."""
