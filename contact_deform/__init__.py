"""contact_deform: learned contact-centric deformation (Romero et al. 2022) for ROS 2.

The core (everything outside ``contact_deform.ros``) never imports rclpy.
"""
__version__ = "0.1.0"
