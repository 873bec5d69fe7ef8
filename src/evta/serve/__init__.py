"""Batched scoring over HTTP (:mod:`evta.serve.server`, ``evta serve``) and its client (:mod:`evta.serve.client`)."""
