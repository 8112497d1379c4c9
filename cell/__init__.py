"""The online system: HAL interfaces, cell configuration, registration, execution, console."""
