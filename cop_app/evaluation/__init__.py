"""Evaluation layer: Monte-Carlo tracking and estimation runs, the campaign, its report and figures."""
