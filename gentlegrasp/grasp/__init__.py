"""The switching grasp controller and its replay check."""
