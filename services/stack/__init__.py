"""Orchestration: the in-process runner, process launch from stack files, recorded sessions."""
