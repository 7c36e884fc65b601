"""Rerun blueprints, built in code and saved as ``.rbl`` files beside this module."""
