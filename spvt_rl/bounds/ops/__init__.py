"""Bound rules per layer family: each op has its IBP rule and its backward/relaxation rule."""
