"""ROS 1 integration: bag import and export, and the live node beside a teach-and-repeat navigator."""
