"""Fitting methods as one family: the interface (:mod:`.base`) and the registry by name (:mod:`.registry`)."""
