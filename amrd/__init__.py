"""amrd: navigation daemon for an autonomous differential-drive service robot.

Where each chapter of the seed thesis lives:
  ch. 3 (MCU link)         amrd.protocol, amrd.drivers, amrd.services.i2c_writer / uart_reader
  ch. 4 (mapping, AMCL)    amrd.slam, amrd.amcl
  ch. 5 (planning/control) amrd.maps, amrd.planning, amrd.control
  ch. 6 (final test)       amrd.sim, amrd.experiment
"""

__version__ = "0.1.0"
