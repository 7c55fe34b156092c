"""The synthetic KITTI-twin world: a static city laid along a trajectory, seen by KITTI's camera and LiDAR."""
