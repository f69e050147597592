"""Benchmarks that compose several services (the planner with generated candidates, plan queries
against a running planner)."""
