from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class Pose2D(_message.Message):
    __slots__ = ("x", "y", "yaw")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    YAW_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    yaw: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ..., yaw: _Optional[float] = ...) -> None: ...

class Point2(_message.Message):
    __slots__ = ("x", "y")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ...) -> None: ...

class Size2(_message.Message):
    __slots__ = ("x", "y")
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    x: float
    y: float
    def __init__(self, x: _Optional[float] = ..., y: _Optional[float] = ...) -> None: ...

class ColorRGBA(_message.Message):
    __slots__ = ("r", "g", "b", "a")
    R_FIELD_NUMBER: _ClassVar[int]
    G_FIELD_NUMBER: _ClassVar[int]
    B_FIELD_NUMBER: _ClassVar[int]
    A_FIELD_NUMBER: _ClassVar[int]
    r: float
    g: float
    b: float
    a: float
    def __init__(self, r: _Optional[float] = ..., g: _Optional[float] = ..., b: _Optional[float] = ..., a: _Optional[float] = ...) -> None: ...

class Arena(_message.Message):
    __slots__ = ("x_min", "x_max", "y_min", "y_max")
    X_MIN_FIELD_NUMBER: _ClassVar[int]
    X_MAX_FIELD_NUMBER: _ClassVar[int]
    Y_MIN_FIELD_NUMBER: _ClassVar[int]
    Y_MAX_FIELD_NUMBER: _ClassVar[int]
    x_min: float
    x_max: float
    y_min: float
    y_max: float
    def __init__(self, x_min: _Optional[float] = ..., x_max: _Optional[float] = ..., y_min: _Optional[float] = ..., y_max: _Optional[float] = ...) -> None: ...

class Obstacle(_message.Message):
    __slots__ = ("kind", "polygon", "height")
    KIND_FIELD_NUMBER: _ClassVar[int]
    POLYGON_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    kind: str
    polygon: _containers.RepeatedCompositeFieldContainer[Point2]
    height: float
    def __init__(self, kind: _Optional[str] = ..., polygon: _Optional[_Iterable[_Union[Point2, _Mapping]]] = ..., height: _Optional[float] = ...) -> None: ...

class Region(_message.Message):
    __slots__ = ("name", "shape", "polygon", "center", "radius", "size", "color")
    class Shape(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        SHAPE_UNSPECIFIED: _ClassVar[Region.Shape]
        CIRCLE: _ClassVar[Region.Shape]
        RECT: _ClassVar[Region.Shape]
        POLYGON: _ClassVar[Region.Shape]
    SHAPE_UNSPECIFIED: Region.Shape
    CIRCLE: Region.Shape
    RECT: Region.Shape
    POLYGON: Region.Shape
    NAME_FIELD_NUMBER: _ClassVar[int]
    SHAPE_FIELD_NUMBER: _ClassVar[int]
    POLYGON_FIELD_NUMBER: _ClassVar[int]
    CENTER_FIELD_NUMBER: _ClassVar[int]
    RADIUS_FIELD_NUMBER: _ClassVar[int]
    SIZE_FIELD_NUMBER: _ClassVar[int]
    COLOR_FIELD_NUMBER: _ClassVar[int]
    name: str
    shape: Region.Shape
    polygon: _containers.RepeatedCompositeFieldContainer[Point2]
    center: Point2
    radius: float
    size: Size2
    color: ColorRGBA
    def __init__(self, name: _Optional[str] = ..., shape: _Optional[_Union[Region.Shape, str]] = ..., polygon: _Optional[_Iterable[_Union[Point2, _Mapping]]] = ..., center: _Optional[_Union[Point2, _Mapping]] = ..., radius: _Optional[float] = ..., size: _Optional[_Union[Size2, _Mapping]] = ..., color: _Optional[_Union[ColorRGBA, _Mapping]] = ...) -> None: ...

class StlNode(_message.Message):
    __slots__ = ("op", "a", "b", "region", "depth", "arity")
    OP_FIELD_NUMBER: _ClassVar[int]
    A_FIELD_NUMBER: _ClassVar[int]
    B_FIELD_NUMBER: _ClassVar[int]
    REGION_FIELD_NUMBER: _ClassVar[int]
    DEPTH_FIELD_NUMBER: _ClassVar[int]
    ARITY_FIELD_NUMBER: _ClassVar[int]
    op: str
    a: int
    b: int
    region: str
    depth: int
    arity: int
    def __init__(self, op: _Optional[str] = ..., a: _Optional[int] = ..., b: _Optional[int] = ..., region: _Optional[str] = ..., depth: _Optional[int] = ..., arity: _Optional[int] = ...) -> None: ...

class Task(_message.Message):
    __slots__ = ("formula", "subset", "template_id", "horizon", "dt", "start_pose", "d_max", "dpsi_max", "robot_radius", "nodes")
    FORMULA_FIELD_NUMBER: _ClassVar[int]
    SUBSET_FIELD_NUMBER: _ClassVar[int]
    TEMPLATE_ID_FIELD_NUMBER: _ClassVar[int]
    HORIZON_FIELD_NUMBER: _ClassVar[int]
    DT_FIELD_NUMBER: _ClassVar[int]
    START_POSE_FIELD_NUMBER: _ClassVar[int]
    D_MAX_FIELD_NUMBER: _ClassVar[int]
    DPSI_MAX_FIELD_NUMBER: _ClassVar[int]
    ROBOT_RADIUS_FIELD_NUMBER: _ClassVar[int]
    NODES_FIELD_NUMBER: _ClassVar[int]
    formula: str
    subset: str
    template_id: str
    horizon: int
    dt: float
    start_pose: Pose2D
    d_max: float
    dpsi_max: float
    robot_radius: float
    nodes: _containers.RepeatedCompositeFieldContainer[StlNode]
    def __init__(self, formula: _Optional[str] = ..., subset: _Optional[str] = ..., template_id: _Optional[str] = ..., horizon: _Optional[int] = ..., dt: _Optional[float] = ..., start_pose: _Optional[_Union[Pose2D, _Mapping]] = ..., d_max: _Optional[float] = ..., dpsi_max: _Optional[float] = ..., robot_radius: _Optional[float] = ..., nodes: _Optional[_Iterable[_Union[StlNode, _Mapping]]] = ...) -> None: ...

class Layout(_message.Message):
    __slots__ = ("layout_id", "family", "arena", "obstacles", "regions")
    LAYOUT_ID_FIELD_NUMBER: _ClassVar[int]
    FAMILY_FIELD_NUMBER: _ClassVar[int]
    ARENA_FIELD_NUMBER: _ClassVar[int]
    OBSTACLES_FIELD_NUMBER: _ClassVar[int]
    REGIONS_FIELD_NUMBER: _ClassVar[int]
    layout_id: str
    family: str
    arena: Arena
    obstacles: _containers.RepeatedCompositeFieldContainer[Obstacle]
    regions: _containers.RepeatedCompositeFieldContainer[Region]
    def __init__(self, layout_id: _Optional[str] = ..., family: _Optional[str] = ..., arena: _Optional[_Union[Arena, _Mapping]] = ..., obstacles: _Optional[_Iterable[_Union[Obstacle, _Mapping]]] = ..., regions: _Optional[_Iterable[_Union[Region, _Mapping]]] = ...) -> None: ...

class EgoState(_message.Message):
    __slots__ = ("t", "x", "y", "yaw", "v", "w")
    T_FIELD_NUMBER: _ClassVar[int]
    X_FIELD_NUMBER: _ClassVar[int]
    Y_FIELD_NUMBER: _ClassVar[int]
    YAW_FIELD_NUMBER: _ClassVar[int]
    V_FIELD_NUMBER: _ClassVar[int]
    W_FIELD_NUMBER: _ClassVar[int]
    t: int
    x: float
    y: float
    yaw: float
    v: float
    w: float
    def __init__(self, t: _Optional[int] = ..., x: _Optional[float] = ..., y: _Optional[float] = ..., yaw: _Optional[float] = ..., v: _Optional[float] = ..., w: _Optional[float] = ...) -> None: ...

class Certificate(_message.Message):
    __slots__ = ("robustness", "min_clearance", "max_step", "max_turn", "stl_ok", "collision_free", "feasible", "planner", "plan_time_s")
    ROBUSTNESS_FIELD_NUMBER: _ClassVar[int]
    MIN_CLEARANCE_FIELD_NUMBER: _ClassVar[int]
    MAX_STEP_FIELD_NUMBER: _ClassVar[int]
    MAX_TURN_FIELD_NUMBER: _ClassVar[int]
    STL_OK_FIELD_NUMBER: _ClassVar[int]
    COLLISION_FREE_FIELD_NUMBER: _ClassVar[int]
    FEASIBLE_FIELD_NUMBER: _ClassVar[int]
    PLANNER_FIELD_NUMBER: _ClassVar[int]
    PLAN_TIME_S_FIELD_NUMBER: _ClassVar[int]
    robustness: float
    min_clearance: float
    max_step: float
    max_turn: float
    stl_ok: bool
    collision_free: bool
    feasible: bool
    planner: str
    plan_time_s: float
    def __init__(self, robustness: _Optional[float] = ..., min_clearance: _Optional[float] = ..., max_step: _Optional[float] = ..., max_turn: _Optional[float] = ..., stl_ok: _Optional[bool] = ..., collision_free: _Optional[bool] = ..., feasible: _Optional[bool] = ..., planner: _Optional[str] = ..., plan_time_s: _Optional[float] = ...) -> None: ...
