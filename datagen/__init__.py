"""The WarehouseSTL generator: layouts, rendering, STL tasks, expert planning, corpus builds."""
