"""Multi-step jobs built from the library: the MetaWorld benchmark (``evta demo``) and RLER (``evta rler``)."""
