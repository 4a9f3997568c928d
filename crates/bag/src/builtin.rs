//! The definitions of the message types auvtwin knows without a schema:
//! a sqlite3 bag of a distribution that stores none (Humble and before),
//! and the ROS 2 bridge's topics. Each is the `ros2msg` text (the root
//! type, then each type it uses after a `===` line), as rosbag2 and MCAP
//! store it; `--msgdef TYPE=FILE` adds any other.

use crate::ros2msg::{MsgDefs, MsgError};

/// One dependency of a definition: its `===` line, `MSG: name`, its body.
macro_rules! dep {
    ($name:literal, $body:literal) => {
        concat!(
            "\n================================================================================\nMSG: ",
            $name,
            "\n",
            $body
        )
    };
}

/// `std_msgs/Header` and what it uses.
macro_rules! header {
    () => {
        concat!(
            dep!(
                "std_msgs/Header",
                "builtin_interfaces/Time stamp\nstring frame_id"
            ),
            dep!("builtin_interfaces/Time", "int32 sec\nuint32 nanosec")
        )
    };
}

/// `geometry_msgs/Twist` and what it uses.
macro_rules! twist {
    () => {
        concat!(
            dep!(
                "geometry_msgs/Twist",
                "geometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular"
            ),
            dep!("geometry_msgs/Vector3", "float64 x\nfloat64 y\nfloat64 z")
        )
    };
}

/// `geometry_msgs/TwistWithCovariance` and what it uses.
macro_rules! twist_with_covariance {
    () => {
        concat!(
            dep!(
                "geometry_msgs/TwistWithCovariance",
                "geometry_msgs/Twist twist\nfloat64[36] covariance"
            ),
            twist!()
        )
    };
}

/// `pkg/msg/Type` and its definition.
const BUILTIN: [(&str, &str); 5] = [
    (
        "nav_msgs/msg/Odometry",
        concat!(
            "std_msgs/Header header\nstring child_frame_id\n",
            "geometry_msgs/PoseWithCovariance pose\ngeometry_msgs/TwistWithCovariance twist",
            header!(),
            dep!(
                "geometry_msgs/PoseWithCovariance",
                "geometry_msgs/Pose pose\nfloat64[36] covariance"
            ),
            dep!(
                "geometry_msgs/Pose",
                "geometry_msgs/Point position\ngeometry_msgs/Quaternion orientation"
            ),
            dep!("geometry_msgs/Point", "float64 x\nfloat64 y\nfloat64 z"),
            dep!(
                "geometry_msgs/Quaternion",
                "float64 x\nfloat64 y\nfloat64 z\nfloat64 w"
            ),
            twist_with_covariance!()
        ),
    ),
    (
        "geometry_msgs/msg/TwistStamped",
        concat!(
            "std_msgs/Header header\ngeometry_msgs/Twist twist",
            header!(),
            twist!()
        ),
    ),
    (
        "geometry_msgs/msg/TwistWithCovarianceStamped",
        concat!(
            "std_msgs/Header header\ngeometry_msgs/TwistWithCovariance twist",
            header!(),
            twist_with_covariance!()
        ),
    ),
    ("std_msgs/msg/Float64", "float64 data"),
    ("std_msgs/msg/Float32", "float32 data"),
];

/// The types with a built-in definition, `pkg/msg/Type`.
pub fn builtin_types() -> impl Iterator<Item = &'static str> {
    BUILTIN.iter().map(|(t, _)| *t)
}

/// The built-in definition of `ty` (`pkg/msg/Type` or `pkg/Type`).
pub fn builtin_definition(ty: &str) -> Option<&'static str> {
    let full = crate::ros2msg::interface_name(ty);
    BUILTIN.iter().find(|(t, _)| *t == full).map(|(_, d)| *d)
}

/// The parsed built-in definitions of `ty`, if it has them.
pub fn builtin(ty: &str) -> Option<Result<MsgDefs, MsgError>> {
    builtin_definition(ty).map(|d| MsgDefs::parse(ty, d))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_built_in_types_hash_as_ros_2_does() {
        // Python rosbags 0.11.9, Typestore(ROS2_JAZZY).hash_rihs01(ty).
        let expected = [
            (
                "nav_msgs/msg/Odometry",
                "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
            ),
            (
                "geometry_msgs/msg/TwistStamped",
                "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
            ),
            (
                "geometry_msgs/msg/TwistWithCovarianceStamped",
                "RIHS01_77b67434531e6529b7a0091357b186b6ebdb17fd9ffd3e0c7ce9d3fb11a44563",
            ),
            (
                "std_msgs/msg/Float64",
                "RIHS01_705ba9c3d1a09df43737eb67095534de36fd426c0587779bda2bc51fe790182a",
            ),
            (
                "std_msgs/msg/Float32",
                "RIHS01_7170d3d8f841f7be3172ce5f4f59f3a4d7f63b0447e8b33327601ad64d83d6e2",
            ),
        ];
        assert_eq!(builtin_types().count(), expected.len());
        for (ty, hash) in expected {
            let defs = builtin(ty).expect("built in").expect("parses");
            assert_eq!(defs.type_name(), ty);
            assert_eq!(defs.rihs01(), hash, "{ty}");
        }
        assert!(
            builtin("std_msgs/Float64").is_some(),
            "pkg/Type names it too"
        );
        assert!(builtin("std_msgs/msg/String").is_none());
    }

    #[test]
    fn bounded_and_nested_types_hash_as_ros_2_does() {
        // rosbags 0.11.9: get_types_from_msg of these texts, hash_rihs01.
        let outer = "byte b\nchar c\nstring<=10 name\nint32[<=5] small\nfloat64[3] fixed\n\
            uint8[] blob\nbool flag\ntest_msgs/Inner[] inners\n\
            ===\nMSG: test_msgs/Inner\nstring[<=3] tags\n";
        let defs = MsgDefs::parse("test_msgs/msg/Outer", outer).unwrap();
        assert_eq!(
            defs.rihs01(),
            "RIHS01_c044de801fbe2eb83f6f1df3aba633c3d059a8f1e0f102536c964e2c7db0fbdf"
        );
        let empty = MsgDefs::parse("test_msgs/msg/Empty", "").unwrap();
        assert_eq!(
            empty.rihs01(),
            "RIHS01_6587ceacfdb97a895b60774d021011c64f8c7299f53322404af4036dec6142dc"
        );
    }
}
