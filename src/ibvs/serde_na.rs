//! serde adaptors for nalgebra types (the crate's nalgebra has no serde
//! feature): vectors and points as `[x, y, z]`, quaternions as
//! `[w, x, y, z]`.

use nalgebra::{Point3, Quaternion, UnitQuaternion, Vector3};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

pub mod vec3 {
    use super::*;
    pub fn serialize<S: Serializer>(v: &Vector3<f64>, s: S) -> Result<S::Ok, S::Error> {
        [v.x, v.y, v.z].serialize(s)
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Vector3<f64>, D::Error> {
        Ok(Vector3::from(<[f64; 3]>::deserialize(d)?))
    }
}

pub mod point3 {
    use super::*;
    pub fn serialize<S: Serializer>(p: &Point3<f64>, s: S) -> Result<S::Ok, S::Error> {
        [p.x, p.y, p.z].serialize(s)
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Point3<f64>, D::Error> {
        Ok(Point3::from(<[f64; 3]>::deserialize(d)?))
    }
}

pub mod unit_quat {
    use super::*;
    pub fn serialize<S: Serializer>(q: &UnitQuaternion<f64>, s: S) -> Result<S::Ok, S::Error> {
        [q.w, q.i, q.j, q.k].serialize(s)
    }
    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<UnitQuaternion<f64>, D::Error> {
        let [w, i, j, k] = <[f64; 4]>::deserialize(d)?;
        Ok(UnitQuaternion::new_normalize(Quaternion::new(w, i, j, k)))
    }
}
