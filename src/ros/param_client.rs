//! A client of a node's ROS 2 parameter services, as `ros2 param list/get/set` uses them
//! (`rcl_interfaces/srv/ListParameters`, `GetParameters`, `SetParameters` under
//! `<node>/...`, the Fast DDS request/reply mapping that Jazzy's default RMW uses). It lets a
//! machine without a ROS 2 installation inspect the nodes, and the tests check the declared
//! parameters over DDS the way the ROS tools would see them.

use std::time::Duration;

use ros2_client::parameters::{ParameterValue, raw};
use ros2_client::rcl_interfaces::{
    GetParametersRequest, GetParametersResponse, ListParametersRequest, ListParametersResponse,
    SetParametersRequest, SetParametersResponse,
};
use ros2_client::{Client, Message, Name, QosProfile, ServiceMapping, ServiceTypeName};

use super::RosError;
use super::context::NetworkSettings;
use super::runtime::{NodeRuntime, tokio_runtime};

/// What to ask a node.
#[derive(Debug, Clone, PartialEq)]
pub enum ParamRequest {
    /// Every parameter name.
    List,
    /// The values of these parameters.
    Get(Vec<String>),
    /// Set one parameter (edam's nodes refuse changes: they read parameters at start).
    Set(String, ParameterValue),
}

/// What the node answered.
#[derive(Debug, Clone, PartialEq)]
pub enum ParamReply {
    /// Parameter names, sorted.
    Names(Vec<String>),
    /// `(name, value)`; [`ParameterValue::NotSet`] for a name the node does not have.
    Values(Vec<(String, ParameterValue)>),
    /// Whether the node took the value, and its reason when not.
    Set {
        /// Accepted.
        successful: bool,
        /// The node's reason.
        reason: String,
    },
}

/// Parses a value as `ros2 param set` does: YAML `true`/`false`, integers, floats, else a
/// string (quote a number to keep it a string).
pub fn parse_value(text: &str) -> ParameterValue {
    match serde_yaml::from_str::<serde_yaml::Value>(text) {
        Ok(serde_yaml::Value::Bool(b)) => ParameterValue::Boolean(b),
        Ok(serde_yaml::Value::Number(n)) if n.is_i64() => {
            ParameterValue::Integer(n.as_i64().unwrap_or_default())
        }
        Ok(serde_yaml::Value::Number(n)) => ParameterValue::Double(n.as_f64().unwrap_or(f64::NAN)),
        Ok(serde_yaml::Value::String(s)) => ParameterValue::String(s),
        _ => ParameterValue::String(text.to_string()),
    }
}

/// A value as `ros2 param get` prints it.
pub fn format_value(v: &ParameterValue) -> String {
    match v {
        ParameterValue::NotSet => "parameter not set".into(),
        ParameterValue::Boolean(b) => format!("Boolean value is: {b}"),
        ParameterValue::Integer(i) => format!("Integer value is: {i}"),
        ParameterValue::Double(d) => format!("Double value is: {d}"),
        ParameterValue::String(s) => format!("String value is: {s}"),
        ParameterValue::ByteArray(a) => format!("Byte values are: {a:?}"),
        ParameterValue::BooleanArray(a) => format!("Boolean values are: {a:?}"),
        ParameterValue::IntegerArray(a) => format!("Integer values are: {a:?}"),
        ParameterValue::DoubleArray(a) => format!("Double values are: {a:?}"),
        ParameterValue::StringArray(a) => format!("String values are: {a:?}"),
    }
}

/// Asks `node` (fully qualified, e.g. `/edam/tracker`), waiting at most `timeout_s` for its
/// services and at most as long again for the answer.
pub fn call(
    node: &str,
    request: &ParamRequest,
    net: &NetworkSettings,
    timeout_s: f64,
) -> Result<ParamReply, RosError> {
    let mut rt = NodeRuntime::start("param_client", ros2_client::NodeOptions::new(), net, false)?;
    let timeout = super::runtime::duration_s(timeout_s.max(0.1));
    let unreachable = |what: &str| RosError::Runtime(format!("{node}: {what}"));
    tokio_runtime()?.block_on(async {
        match request {
            ParamRequest::List => {
                let c: Client<ListParametersRequest, ListParametersResponse> =
                    client(&mut rt, node, "list_parameters", "ListParameters")?;
                let req = ListParametersRequest {
                    prefixes: vec![],
                    depth: 0,
                };
                let resp = ask(&rt, &c, req, timeout)
                    .await
                    .map_err(|e| unreachable(&e))?;
                let mut names = resp.result.names;
                names.sort();
                Ok(ParamReply::Names(names))
            }
            ParamRequest::Get(names) => {
                let c: Client<GetParametersRequest, GetParametersResponse> =
                    client(&mut rt, node, "get_parameters", "GetParameters")?;
                let req = GetParametersRequest {
                    names: names.clone(),
                };
                let resp = ask(&rt, &c, req, timeout)
                    .await
                    .map_err(|e| unreachable(&e))?;
                if resp.values.len() != names.len() {
                    return Err(unreachable(&format!(
                        "asked for {} values, got {}",
                        names.len(),
                        resp.values.len()
                    )));
                }
                Ok(ParamReply::Values(
                    names
                        .iter()
                        .cloned()
                        .zip(resp.values.into_iter().map(ParameterValue::from))
                        .collect(),
                ))
            }
            ParamRequest::Set(name, value) => {
                let c: Client<SetParametersRequest, SetParametersResponse> =
                    client(&mut rt, node, "set_parameters", "SetParameters")?;
                let req = SetParametersRequest {
                    parameter: vec![raw::Parameter {
                        name: name.clone(),
                        value: value.clone().into(),
                    }],
                };
                let resp = ask(&rt, &c, req, timeout)
                    .await
                    .map_err(|e| unreachable(&e))?;
                let r = resp
                    .results
                    .into_iter()
                    .next()
                    .ok_or_else(|| unreachable("set_parameters answered with no result"))?;
                Ok(ParamReply::Set {
                    successful: r.successful,
                    reason: r.reason,
                })
            }
        }
    })
}

fn client<Req, Resp>(
    rt: &mut NodeRuntime,
    node: &str,
    service: &str,
    type_name: &str,
) -> Result<Client<Req, Resp>, RosError>
where
    Req: Message + Clone + 'static,
    Resp: Message + 'static,
{
    let what = format!("{node}/{service}");
    let name = Name::new(node, service).map_err(|e| RosError::create(&what, e))?;
    // The servers' QoS (ros2-client: reliable, keep last 1).
    let qos = QosProfile::publisher_default();
    rt.node
        .create_client::<Req, Resp>(
            ServiceMapping::Enhanced,
            &name,
            &ServiceTypeName::new("rcl_interfaces", type_name),
            qos.clone(),
            qos,
        )
        .map_err(|e| RosError::create(what, e))
}

async fn ask<Req, Resp>(
    rt: &NodeRuntime,
    c: &Client<Req, Resp>,
    req: Req,
    timeout: Duration,
) -> Result<Resp, String>
where
    Req: Message + Clone + 'static,
    Resp: Message + 'static,
{
    tokio::time::timeout(timeout, c.wait_for_service(&rt.node))
        .await
        .map_err(|_| {
            format!(
                "no parameter service within {:.1} s (is the node running, on this domain?)",
                timeout.as_secs_f64()
            )
        })?;
    // A matched reader may still miss a request sent in the same instant: give discovery a
    // moment, then retry once on a timeout.
    tokio::time::sleep(Duration::from_millis(200)).await;
    for attempt in 0..2 {
        match tokio::time::timeout(timeout / 2, c.async_call_service(req.clone())).await {
            Ok(Ok(resp)) => return Ok(resp),
            Ok(Err(e)) => return Err(format!("the service call failed: {e:?}")),
            Err(_) if attempt == 0 => continue,
            Err(_) => {}
        }
    }
    Err(format!("no answer within {:.1} s", timeout.as_secs_f64()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_parse_as_ros2_param_set_does() {
        assert_eq!(parse_value("true"), ParameterValue::Boolean(true));
        assert_eq!(parse_value("4"), ParameterValue::Integer(4));
        assert_eq!(parse_value("0.5"), ParameterValue::Double(0.5));
        assert_eq!(
            parse_value("adaptive"),
            ParameterValue::String("adaptive".into())
        );
        assert_eq!(parse_value("'4'"), ParameterValue::String("4".into()));
        assert_eq!(
            format_value(&ParameterValue::Integer(3)),
            "Integer value is: 3"
        );
    }
}
