"""Rerun recordings, blueprints and PNG reports for every stage."""
