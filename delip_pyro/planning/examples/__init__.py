"""Problems written against the simulator protocol alone, as a new POMDP would be: :mod:`.tiger`."""
