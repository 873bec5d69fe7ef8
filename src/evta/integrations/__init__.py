"""Adapters that let other frameworks use evta reward models (:mod:`evta.integrations.rlinf`)."""
