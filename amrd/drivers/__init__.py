"""Hardware I/O. Each device kind has one small interface with a real and a simulated backend
(python-can style): serial ports (`serial.py`), the I2C bus (`i2c.py`), the RPLIDAR (`rplidar.py`)."""
