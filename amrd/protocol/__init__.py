"""Pure byte codecs (no I/O, no asyncio): the seed's fixed-point floats (``fixedpoint``), the
I2C messages of Table 3.1 (``i2c_messages``), the UART feedback frames of Table 3.2
(``uart_frames``), the MCU program as a state machine (``mcu_logic``), the localization tuning
ramp (``ramp``) and the RPLIDAR wire protocol (``rplidar``).

Submodules are imported where they are used; this package imports nothing, so loading one codec
never pays for another.
"""
