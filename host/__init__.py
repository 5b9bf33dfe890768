"""The host coordinator: grasp planning, force distribution, supervision, console and log tools."""
